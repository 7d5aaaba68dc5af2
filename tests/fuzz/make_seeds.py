#!/usr/bin/env python3
"""Writes the fuzz targets' seed corpora into tests/fuzz/corpus/.

Seeds are small on purpose (the largest is a few tens of KiB): cut-down
copies of the real inputs (the tiny checkpoint's pickle and first storages,
crops of the Middlebury pair and its ground-truth PFM), the example daemon
configuration, valid request headers, and hand-made files that reach each
reader's other branches (dtypes, strides, byte orders, channel counts).

Usage (from the repository root):
    python3 tests/fuzz/make_seeds.py [--data DIR] [--tiny FILE]

Standard library only; the one JPEG seed is made with Pillow when it is
installed and kept as committed otherwise. Re-running rewrites every seed
it makes and leaves other files (e.g. regression inputs) alone.
"""

import argparse
import io
import json
import pickletools
import struct
import zipfile
import zlib
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
CORPUS = HERE / "corpus"


def write(target, name, data):
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


# --- checkpoints ---------------------------------------------------------


class Pkl:
    """A protocol-2 pickle written opcode by opcode, memoised as torch does."""

    def __init__(self):
        self.b = bytearray(b"\x80\x02")
        self.memo = {}

    def op(self, code):
        self.b += code
        return self

    def put(self):
        n = len(self.memo) + 1000
        self.b += b"r" + struct.pack("<I", n)
        return n

    def str(self, s):
        raw = s.encode()
        self.b += b"X" + struct.pack("<I", len(raw)) + raw
        return self

    def int(self, v):
        if 0 <= v < 256:
            self.b += b"K" + bytes([v])
        elif 0 <= v < 65536:
            self.b += b"M" + struct.pack("<H", v)
        elif -(2**31) <= v < 2**31:
            self.b += b"J" + struct.pack("<i", v)
        else:
            raw = v.to_bytes(8, "little", signed=True)
            self.b += b"\x8a\x08" + raw
        return self

    def glob(self, module, name):
        key = (module, name)
        if key in self.memo:
            self.b += b"j" + struct.pack("<I", self.memo[key])
        else:
            self.b += b"c" + f"{module}\n{name}\n".encode()
            self.memo[key] = self.put()
        return self

    def ints(self, vs):
        if len(vs) == 1:
            return self.int(vs[0]).op(b"\x85")
        self.op(b"(")
        for v in vs:
            self.int(v)
        return self.op(b"t")

    def ordered_dict(self):
        return self.glob("collections", "OrderedDict").op(b")R")

    def tensor(self, cls, key, numel, offset, size, stride, parameter=False):
        if parameter:
            self.glob("torch._utils", "_rebuild_parameter").op(b"(")
        self.glob("torch._utils", "_rebuild_tensor_v2").op(b"((")
        self.str("storage").glob("torch", cls).str(key).str("cpu").int(numel)
        self.op(b"tQ").int(offset).ints(size).ints(stride)
        self.op(b"\x89").ordered_dict().op(b"tR")
        if parameter:
            self.op(b"\x88").ordered_dict().op(b"tR")
        return self

    def state_dict(self, tensors):
        self.op(b"}").str("state_dict").ordered_dict().op(b"(")
        for name, t in tensors:
            self.str(name).tensor(*t)
        return bytes(self.op(b"us.").b)


def contiguous(size):
    stride = [1] * len(size)
    for d in range(len(size) - 2, -1, -1):
        stride[d] = stride[d + 1] * size[d + 1]
    return stride


def f32(vals):
    return b"".join(struct.pack("<f", v) for v in vals)


def pth(folder, pkl, storages, extra=()):
    """A torch.save-like zip of stored entries."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{folder}/data.pkl", pkl)
        z.writestr(f"{folder}/byteorder", b"little")
        for name, data in extra:
            z.writestr(f"{folder}/{name}", data)
        for key, data in storages:
            z.writestr(f"{folder}/data/{key}", data)
    return buf.getvalue()


def synthetic_tensors():
    """Over the pickle target's storages: f32 keys 0-2 (16 elements), f16
    key 3 (16), f64 key 4 (2)."""
    return [
        ("a.weight", ("FloatStorage", "0", 16, 0, [2, 2, 2, 2], contiguous([2, 2, 2, 2]))),
        ("a.bias", ("FloatStorage", "1", 16, 4, [4], [1])),
        ("shared.t", ("FloatStorage", "0", 16, 1, [3, 2], [1, 3])),
        ("half", ("HalfStorage", "3", 16, 0, [4, 4], [4, 1])),
        ("double", ("DoubleStorage", "4", 2, 0, [2], [1])),
        ("scalar", ("FloatStorage", "2", 16, 15, [], [])),
        ("empty", ("FloatStorage", "2", 16, 0, [0, 3], [3, 1])),
        ("param", ("FloatStorage", "2", 16, 0, [16], [1], True)),
    ]


def real_pickle_parts(pkl):
    """(offsets where each state_dict entry's key starts, offset of the
    SETITEMS that closes the state_dict, offset after the first metadata
    entry) of the real tiny checkpoint's pickle."""
    ops = list(pickletools.genops(pkl))
    starts, close = [], None
    for i, (op, arg, pos) in enumerate(ops):
        if op.name == "BINUNICODE" and i + 2 < len(ops):
            nxt = ops[i + 2]
            if (nxt[0].name == "GLOBAL" and "_rebuild_tensor_v2" in str(nxt[1])) or (
                nxt[0].name in ("BINGET", "LONG_BINGET") and nxt[1] == ops_memo_rebuild(ops)
            ):
                starts.append(pos)
        if op.name == "SETITEMS" and close is None and starts:
            close = pos
    # The metadata: `}` '_metadata' OrderedDict() MARK '' {'version': 1} ...
    meta_end = None
    for op, arg, pos in ops:
        if pos > close and op.name == "SETITEM":
            meta_end = pos + 1
            break
    return starts, close, meta_end


def storage_keys(pkl):
    """The storage keys the persistent ids of a (partial) pickle name."""
    ops = [(op.name, arg) for op, arg, _ in pickletools.genops(pkl + b".")
           if op.name not in ("BINPUT", "LONG_BINPUT")]
    keys = []
    for i, (name, arg) in enumerate(ops):
        if name == "BINUNICODE" and arg == "storage" and i + 2 < len(ops):
            key = ops[i + 2][1]
            if key not in keys:
                keys.append(key)
    return keys


_rebuild_memo = {}


def ops_memo_rebuild(ops):
    if "v" not in _rebuild_memo:
        for i, (op, arg, pos) in enumerate(ops):
            if op.name == "GLOBAL" and "_rebuild_tensor_v2" in str(arg):
                _rebuild_memo["v"] = ops[i + 1][1]
                break
    return _rebuild_memo["v"]


def checkpoint_seeds(tiny):
    tensors = synthetic_tensors()
    pkl = Pkl().state_dict(tensors)
    write("pickle", "synthetic_all_dtypes.pkl", pkl)
    write("pickle", "synthetic_protocol4.pkl",
          b"\x80\x04\x95\x10\x00\x00\x00\x00\x00\x00\x00" + Pkl().state_dict(tensors[:2])[2:])
    storages = [(str(k), f32(range(16))) for k in range(3)]
    storages += [("3", bytes([0x00, 0x3C]) * 16), ("4", struct.pack("<d", 0.5) * 2)]
    write("pth", "synthetic_all_dtypes.pth", pth("archive", pkl, storages))
    huge = Pkl().state_dict([("huge", ("FloatStorage", "0", 2**40, 0, [2**20, 2**20], [2**20, 1]))])
    write("pth", "huge_declared_storage.pth", pth("archive", huge, [("0", f32([1.0]))]))
    write("pickle", "huge_declared_storage.pkl", huge)

    if tiny is None or not tiny.is_file():
        print(f"skipped the real-checkpoint seeds: {tiny} not found")
    else:
        with zipfile.ZipFile(tiny) as z:
            folder = z.namelist()[0].split("/")[0]
            real = z.read(f"{folder}/data.pkl")
            starts, close, meta_end = real_pickle_parts(real)
            extra = [(n.split("/", 1)[1], z.read(n)) for n in z.namelist()
                     if "/data/" not in n and not n.endswith("data.pkl") and not n.endswith("byteorder")]
            for n_tensors in (4, 12):
                head = real[: starts[n_tensors]]
                # Close the state_dict's SETITEMS, add it to the top dict, stop.
                short = head + b"us."
                # The same with the first `_metadata` entry and its BUILD.
                with_meta = head + real[close:meta_end] + b"usbs."
                write("pickle", f"real_first{n_tensors}.pkl", short)
                write("pickle", f"real_first{n_tensors}_metadata.pkl", with_meta)
                stor = [(k, z.read(f"{folder}/data/{k}")) for k in storage_keys(head)]
                write("pth", f"real_first{n_tensors}.pth", pth(folder, with_meta, stor, extra))

    def st(tensors):
        at, fields, blobs = 0, {}, []
        for name, dtype, shape, data in tensors:
            fields[name] = {"dtype": dtype, "shape": shape, "data_offsets": [at, at + len(data)]}
            at += len(data)
            blobs.append(data)
        fields["__metadata__"] = {"format": "pt"}
        header = json.dumps(fields, separators=(",", ":")).encode()
        return struct.pack("<Q", len(header)) + header + b"".join(blobs)

    write("safetensors", "synthetic_all_dtypes.safetensors", st([
        ("a", "F32", [2, 3], f32(range(6))),
        ("h", "F16", [2], bytes([0, 0x3C, 0, 0xC0])),
        ("b", "BF16", [1, 2], bytes([0x80, 0x3F, 0, 0])),
        ("d", "F64", [1], struct.pack("<d", 2.5)),
        ("s", "F32", [], f32([7])),
        ("e", "F32", [0, 4], b""),
    ]))
    write("safetensors", "huge_declared_shape.safetensors",
          st([("huge", "F32", [2**31, 2**31], f32([1.0]))]))
    real_st = tiny.with_suffix(".safetensors") if tiny else None
    if real_st is None or not real_st.is_file():
        print(f"skipped the real safetensors seed: {real_st} not found")
    else:
        raw = real_st.read_bytes()
        n = struct.unpack("<Q", raw[:8])[0]
        header = json.loads(raw[8 : 8 + n])
        items = sorted(((k, v) for k, v in header.items() if k != "__metadata__"),
                       key=lambda kv: kv[1]["data_offsets"][0])
        picked = []
        smallest = sorted(items, key=lambda kv: kv[1]["data_offsets"][1] - kv[1]["data_offsets"][0])
        keep = {k for k, _ in smallest[:8]}
        for k, v in (kv for kv in items if kv[0] in keep):
            a, b = v["data_offsets"]
            picked.append((k, v["dtype"], v["shape"], raw[8 + n + a : 8 + n + b]))
        write("safetensors", "real_smallest8.safetensors", st(picked))


# --- images ----------------------------------------------------------------


def png_chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png(width, height, bit_depth, color_type, rows):
    """Rows are already-packed sample bytes; every row gets filter type
    `i % 5` so that all five filters appear (the decoder must undo them)."""
    bpp = max(1, {0: 1, 2: 3, 4: 2, 6: 4}[color_type] * bit_depth // 8)
    raw = bytearray()
    prev = bytes(len(rows[0]))
    for i, row in enumerate(rows):
        f = i % 5
        out = bytearray()
        for x, v in enumerate(row):
            a = row[x - bpp] if x >= bpp else 0
            b = prev[x]
            c = prev[x - bpp] if x >= bpp else 0
            if f == 0:
                p = 0
            elif f == 1:
                p = a
            elif f == 2:
                p = b
            elif f == 3:
                p = (a + b) // 2
            else:
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            out.append((v - p) & 0xFF)
        raw += bytes([f]) + out
        prev = row
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr)
            + png_chunk(b"IDAT", zlib.compress(bytes(raw), 9)) + png_chunk(b"IEND", b""))


def read_png_rgb8(path):
    """Decodes an 8-bit RGB, non-interlaced PNG (the Middlebury images)."""
    data = path.read_bytes()
    pos, idat, ihdr = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    w, h, depth, color, _, _, interlace = ihdr
    assert (depth, color, interlace) == (8, 2, 0), ihdr
    raw, bpp, stride = zlib.decompress(idat), 3, 3 * w
    rows, prev = [], bytearray(stride)
    for y in range(h):
        f = raw[y * (stride + 1)]
        line = bytearray(raw[y * (stride + 1) + 1 : (y + 1) * (stride + 1)])
        for x in range(stride):
            a = line[x - bpp] if x >= bpp else 0
            b = prev[x]
            c = prev[x - bpp] if x >= bpp else 0
            if f == 1:
                line[x] = (line[x] + a) & 0xFF
            elif f == 2:
                line[x] = (line[x] + b) & 0xFF
            elif f == 3:
                line[x] = (line[x] + (a + b) // 2) & 0xFF
            elif f == 4:
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                line[x] = (line[x] + (a if pa <= pb and pa <= pc else (b if pb <= pc else c))) & 0xFF
        rows.append(bytes(line))
        prev = line
    return w, h, rows


def read_pfm(path):
    data = path.read_bytes()
    toks, pos = [], 0
    while len(toks) < 4:
        while data[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while not data[pos : pos + 1].isspace():
            pos += 1
        toks.append(data[start:pos])
    w, h, scale = int(toks[1]), int(toks[2]), float(toks[3])
    body = data[pos + 1 :]
    fmt = "<" if scale < 0 else ">"
    vals = struct.unpack(f"{fmt}{w * h}f", body[: 4 * w * h])
    # PFM rows run bottom to top: make row 0 the top one.
    return w, h, [vals[(h - 1 - y) * w : (h - y) * w] for y in range(h)]


def image_seeds(data_dir):
    left = data_dir / "motorcycle_left.png"
    gt = data_dir / "motorcycle_disp0GT.pfm"
    if left.is_file():
        w, h, rows = read_png_rgb8(left)
        x0, y0, cw, ch = 300, 200, 24, 16
        crop = [r[3 * x0 : 3 * (x0 + cw)] for r in rows[y0 : y0 + ch]]
        gray = [bytes(row[3 * i + 1] for i in range(cw)) for row in crop]
        write("image", "motorcycle_crop_rgb.png", png(cw, ch, 8, 2, crop))
        write("image", "motorcycle_crop_gray.png", png(cw, ch, 8, 0, gray))
        rgba = [b"".join(row[3 * i : 3 * i + 3] + b"\xff" for i in range(cw)) for row in crop]
        write("image", "motorcycle_crop_rgba.png", png(cw, ch, 8, 6, rgba))
        rgb16 = [b"".join(bytes([v, v]) for v in row) for row in crop]
        write("image", "motorcycle_crop_rgb16.png", png(cw, ch, 16, 2, rgb16))
        write("image", "motorcycle_crop.ppm", f"P6\n{cw} {ch}\n255\n".encode() + b"".join(crop))
        write("image", "motorcycle_crop.pgm", f"P5\n# crop\n{cw} {ch}\n255\n".encode() + b"".join(gray))
        write("image", "motorcycle_crop_ascii.pgm",
              f"P2\n{cw} {ch}\n255\n".encode() + b"\n".join(
                  b" ".join(str(v).encode() for v in row) for row in gray) + b"\n")
        try:
            from PIL import Image

            img = Image.frombytes("RGB", (cw, ch), b"".join(crop))
            buf = io.BytesIO()
            img.save(buf, "JPEG", quality=80)
            write("image", "motorcycle_crop.jpg", buf.getvalue())
        except ImportError:
            print("Pillow not installed: the JPEG seed is kept as it is")
    else:
        print(f"skipped the image seeds: {left} not found")

    if gt.is_file():
        w, h, rows = read_pfm(gt)
        x0, y0, cw, ch = 300, 200, 16, 8
        crop = [r[x0 : x0 + cw] for r in rows[y0 : y0 + ch]]
        bottom_up = list(reversed(crop))
        le = b"".join(struct.pack(f"<{cw}f", *r) for r in bottom_up)
        be = b"".join(struct.pack(f">{cw}f", *r) for r in bottom_up)
        write("pfm", "gt_crop_le.pfm", f"Pf\n{cw} {ch}\n-1.0\n".encode() + le)
        write("pfm", "gt_crop_be.pfm", f"Pf {cw} {ch} 1.0\n".encode() + be)
        write("pfm", "gt_crop_crlf.pfm", f"Pf\r\n{cw} {ch}\r\n-1\r\n".encode() + le)
        rgb = b"".join(struct.pack("<3f", v, v, v) for r in bottom_up for v in r)
        write("pfm", "gt_crop_color.pfm", f"PF\n{cw} {ch}\n-1\n".encode() + rgb)

        def kitti(v):
            return 0 if v != v or v == float("inf") or v <= 0 else min(65535, max(1, round(v * 256)))

        rows16 = [b"".join(struct.pack(">H", kitti(v)) for v in r) for r in crop]
        write("png16", "gt_crop_disparity.png", b"\x00" + png(cw, ch, 16, 0, rows16))
        prob = [b"".join(struct.pack(">H", (37 * x + 911 * y) % 65536) for x in range(cw)) for y in range(ch)]
        write("png16", "probability.png", b"\x01" + png(cw, ch, 16, 0, prob))
        pgm16 = f"P5\n{cw} {ch}\n65535\n".encode() + b"".join(rows16)
        write("png16", "gt_crop_disparity.pgm", b"\x00" + pgm16)
        write("png16", "eight_bit_refused.png", b"\x00" + png(4, 2, 8, 0, [b"\x01\x02\x03\x04"] * 2))
    else:
        print(f"skipped the PFM and PNG16 seeds: {gt} not found")


# --- requests and configuration ---------------------------------------------

MAGIC = struct.unpack("<I", b"S2M2")[0]


def header(width, height, stride, fmt, left, right, version=4, tiling=0, fallback=0,
           min_disp=0, outputs=7, preview=0, neg=0, iters=255, budget=0, scale=0,
           engine=0, max_disp=0, deadline=0):
    """The 80-byte RequestHeader (schemas/src/header.rs, offsets asserted there)."""
    h = struct.pack("<IIQQQIIIIQQBBhBBBBIBBh", MAGIC, version, 7, 0, deadline, width, height,
                    stride, fmt, left, right, tiling, fallback, min_disp, outputs, preview,
                    neg, iters, budget, scale, engine, max_disp)
    assert len(h) == 80
    return h


def request(h, payload_len, max_w=0, max_h=0, budget_mib=0, network=1):
    return h + struct.pack("<QHHHB", payload_len, max_w, max_h, budget_mib, network)


def request_seeds():
    w, h = 64, 48
    rb = 3 * w
    write("request", "rgb8_packed", request(header(w, h, rb, 1, 0, rb * h), 2 * rb * h))
    write("request", "gray8", request(header(w, h, w, 2, 0, w * h), 2 * w * h))
    write("request", "bgr8_padded_stride", request(header(w, h, rb + 64, 3, 0, (rb + 64) * h),
                                                   2 * (rb + 64) * h))
    # Side by side: the two images interleave rows of one frame.
    write("request", "side_by_side", request(header(w, h, 2 * rb, 1, 0, rb), 2 * rb * h))
    write("request", "right_first", request(header(w, h, rb, 1, rb * h, 0), 2 * rb * h))
    write("request", "classical_range", request(
        header(w, h, rb, 1, 0, rb * h, engine=2, min_disp=-8, max_disp=32, fallback=1), 2 * rb * h,
        network=0))
    write("request", "preview_budget", request(
        header(w, h, rb, 1, 0, rb * h, preview=1, scale=2, budget=64, iters=2, tiling=4), 2 * rb * h,
        budget_mib=512))
    v3 = bytearray(header(w, h, rb, 1, 0, rb * h, version=3))
    v3[64:68] = struct.pack("<I", 3)
    write("request", "protocol3", request(bytes(v3), 2 * rb * h))
    write("request", "max_frame", request(header(2448, 2048, 3 * 2448, 1, 0, 3 * 2448 * 2048),
                                          2 * 3 * 2448 * 2048))
    write("request", "tall_narrow", request(header(1, 600, 1, 2, 0, 600), 1200, max_w=16, max_h=700))


REMOTE_MAGIC = struct.unpack("<I", b"S2RZ")[0]


def envelope(encoding):
    return struct.pack("<IIII", REMOTE_MAGIC, 1, encoding, 0)


def response_header(width, height, offsets, status=1, scale=1):
    """The 256-byte ResponseHeader (schemas/src/header.rs): the fields up to
    `scale`, then zeros (timings, device, memory, units, engine)."""
    h = struct.pack("<IIQIIIIQQQIIII", MAGIC, 4, 7, status, 0, width, height, *offsets,
                    0, 0, 1, scale)
    return h + bytes(256 - len(h))


def remote_seeds():
    w, h = 8, 4
    rb = 3 * w
    pair = bytes(range(256))[: 2 * rb * h]
    write("remote", "request_f32", b"\x00" + envelope(0) + header(w, h, rb, 1, 0, rb * h) + pair)
    write("remote", "request_f16", b"\x00" + envelope(1) + header(w, h, rb, 1, 0, rb * h) + pair)
    n = w * h
    plane = (4 * n + 63) // 64 * 64
    offsets = (64, 64 + plane, 64 + 2 * plane)
    f32 = bytes(64) + b"".join(struct.pack(f"<{n}f", *[k + i / 8 for i in range(n)]) + bytes(plane - 4 * n)
                               for k in range(3))
    write("remote", "reply_f32", b"\x01" + envelope(0) + response_header(w, h, offsets) + f32)
    f16 = bytes(64) + b"".join(struct.pack(f"<{n}e", *[k + i / 8 for i in range(n)]) for k in range(3))
    write("remote", "reply_f16", b"\x01" + envelope(1) + response_header(w, h, offsets) + f16)
    write("remote", "reply_refused", b"\x01" + envelope(1) + response_header(0, 0, (0, 0, 0), 3, 0))


def config_seeds():
    example = ROOT / "daemon" / "s2m2d.example.toml"
    write("config", "example.toml", example.read_bytes())
    write("config", "classical_budget.toml", b'service_name = "cam/front"\nmemory_budget = "1.25GiB"\n'
          b'backend = "cpu"\nmax_clients = 64\nin_flight_per_client = 8\nlane_depth = 8\n'
          b'queue_policy = "reject"\nlog_filter = "warn,s2m2=debug"\nipc_prefix = "t_1-a."\n')
    write("config", "wgpu_f16.toml", b'checkpoint = "w.safetensors"\nbackend = "wgpu"\n'
          b'adapter = "llvmpipe"\nf16 = true\npreemption = false\nmax_in_progress = 16\n'
          b'unit_target_ms = 60000\nhousekeeping_interval_ms = 10\nrefinement_iterations = 0\n'
          b'max_frame_width = 16384\nmax_frame_height = 1\n')
    write("config", "empty.toml", b"")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--tiny", type=Path, default=ROOT.parent / "shared" / "golden" / "tiny" / "weights.pth")
    args = ap.parse_args()
    checkpoint_seeds(args.tiny)
    image_seeds(args.data)
    request_seeds()
    remote_seeds()
    config_seeds()
    sizes = sorted((p.stat().st_size, p) for p in CORPUS.rglob("*") if p.is_file())
    print(f"{len(sizes)} seeds, largest {sizes[-1][0]} bytes ({sizes[-1][1].relative_to(ROOT)})")


if __name__ == "__main__":
    main()
