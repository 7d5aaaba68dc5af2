"""The wire mirrors against schemas/README.md, without a daemon.

Run with ``python python/tests/test_wire.py`` (plain unittest); the Rust
test ``tests/tests/python_client.rs`` runs it too.
"""

import ctypes
import unittest

import numpy as np

import s2m2
from s2m2 import Outputs, PixelFormat, Reason, RequestHeader, ResponseHeader, Status, Timings
from s2m2.client import _apply_options, _check_answer, _check_planes, _image_format
from s2m2.wire import request_layout, response_layout

# (field, offset, size) of protocol version 5, from the tables of schemas/README.md
# (the Rust test python_client.rs also compares each with the Rust offset_of!).
REQUEST_FIELDS = [
    ("magic", 0, 4),
    ("version", 4, 4),
    ("request_id", 8, 8),
    ("capture_timestamp_ns", 16, 8),
    ("deadline_ns", 24, 8),
    ("width", 32, 4),
    ("height", 36, 4),
    ("row_stride", 40, 4),
    ("pixel_format", 44, 2),
    ("rig", 46, 2),
    ("left_offset", 48, 8),
    ("right_offset", 56, 8),
    ("tiling", 64, 1),
    ("fallback", 65, 1),
    ("min_disparity", 66, 2),
    ("outputs", 68, 1),
    ("preview", 69, 1),
    ("allow_negative_disparity", 70, 1),
    ("refinement_iterations", 71, 1),
    ("memory_budget_mib", 72, 4),
    ("preview_scale", 76, 1),
    ("engine", 77, 1),
    ("max_disparity", 78, 2),
]
RESPONSE_FIELDS = [
    ("magic", 0, 4),
    ("version", 4, 4),
    ("request_id", 8, 8),
    ("status", 16, 4),
    ("reason", 20, 4),
    ("width", 24, 4),
    ("height", 28, 4),
    ("disparity_offset", 32, 8),
    ("confidence_offset", 40, 8),
    ("occlusion_offset", 48, 8),
    ("model_channels", 56, 4),
    ("model_blocks", 60, 4),
    ("backend", 64, 4),
    ("scale", 68, 4),
    ("timings", 72, 104),
    ("device", 176, 64),
    ("memory_bytes", 240, 8),
    ("units", 248, 4),
    ("engine", 252, 1),
    ("fallback", 253, 1),
    ("rectified", 254, 1),
    ("reserved1", 255, 1),
]
TIMINGS_FIELDS = [
    ("queue_wait_ns", 0, 8),
    ("upload_ns", 8, 8),
    ("stages_ns", 16, 64),
    ("depth_offset", 80, 8),
    ("download_ns", 88, 8),
    ("total_ns", 96, 8),
]


class Layout(unittest.TestCase):
    def check(self, struct, fields, size):
        self.assertEqual(ctypes.sizeof(struct), size)
        self.assertEqual([f[0] for f in struct._fields_], [f[0] for f in fields])
        for name, offset, width in fields:
            descriptor = getattr(struct, name)
            self.assertEqual((descriptor.offset, descriptor.size), (offset, width), name)

    def test_headers_as_the_readme_lays_them_out(self):
        self.check(RequestHeader, REQUEST_FIELDS, 80)
        self.check(ResponseHeader, RESPONSE_FIELDS, 256)
        self.check(Timings, TIMINGS_FIELDS, 104)
        self.assertEqual(ctypes.alignment(RequestHeader), 8)
        self.assertEqual(ctypes.alignment(ResponseHeader), 8)

    def test_type_names_are_the_services(self):
        self.assertEqual(RequestHeader.type_name(), "S2m2RequestHeader")
        self.assertEqual(ResponseHeader.type_name(), "S2m2ResponseHeader")

    def test_signed_fields(self):
        h = RequestHeader()
        h.min_disparity, h.max_disparity = -32768, 32767
        raw = bytes(h)
        self.assertEqual(raw[66:68], (-32768).to_bytes(2, "little", signed=True))
        self.assertEqual(raw[78:80], (32767).to_bytes(2, "little", signed=True))

    def test_pixel_format_and_rig_share_the_old_u32(self):
        h = RequestHeader()
        h.pixel_format, h.rig = int(PixelFormat.GRAY8), 0x1234
        self.assertEqual(bytes(h)[44:48], bytes([2, 0, 0x34, 0x12]))
        h.rig = 0
        # Without a rig, bytes 44..48 read as version 4's u32 pixel format.
        self.assertEqual(int.from_bytes(bytes(h)[44:48], "little"), 2)

    def test_a_reset_header_is_a_default_request(self):
        h = RequestHeader()
        ctypes.memset(ctypes.addressof(h), 0xAB, ctypes.sizeof(h))
        h.reset(7)
        self.assertEqual(bytes(h)[:4], b"S2M2")
        self.assertEqual((h.version, h.request_id, h.outputs), (5, 7, 7))
        self.assertEqual(h.refinement_iterations, 255)
        for name in ("width", "pixel_format", "rig", "tiling", "engine", "preview_scale",
                     "deadline_ns"):
            self.assertEqual(getattr(h, name), 0, name)

    def test_codes(self):
        self.assertEqual(s2m2.PROTOCOL_MAGIC, int.from_bytes(b"S2M2", "little"))
        self.assertEqual(s2m2.PROTOCOL_VERSION, 5)
        self.assertEqual([int(p) for p in PixelFormat], [1, 2, 3])
        self.assertEqual([p.bytes_per_pixel for p in PixelFormat], [3, 1, 3])
        self.assertEqual([int(s) for s in Status], list(range(1, 9)))
        self.assertEqual([int(r) for r in Reason], list(range(1, 19)))
        self.assertEqual(Reason.DEPTH_WITHOUT_RIG.wire_name, "depth-without-rig")
        self.assertEqual(Reason.UNKNOWN_RIG.wire_name, "unknown-rig")
        self.assertEqual(Reason.RIG_SIZE_MISMATCH.wire_name, "rig-size-mismatch")
        self.assertEqual(Reason.UNKNOWN_PIXEL_FORMAT.wire_name, "unknown-pixel-format")
        self.assertEqual(str(Status.INVALID_REQUEST), "invalid-request")
        self.assertEqual(int(Outputs.ALL), 7)
        self.assertEqual(int(Outputs.DEPTH), 8)
        self.assertEqual(int(Outputs.ALL | Outputs.DEPTH), 15)


class Layouts(unittest.TestCase):
    def test_response_layouts_of_the_readme(self):
        l = response_layout(2448, 2048, 7)
        self.assertEqual(
            (l.plane_len, l.disparity_offset, l.confidence_offset, l.occlusion_offset),
            (20054016, 64, 20054080, 40108096),
        )
        self.assertEqual(l.total_len, 60162112)
        l = response_layout(640, 480, 7)
        self.assertEqual((l.confidence_offset, l.occlusion_offset, l.total_len),
                         (1228864, 2457664, 3686464))
        l = response_layout(5, 3, Outputs.DISPARITY | Outputs.OCCLUSION)
        self.assertEqual((l.disparity_offset, l.confidence_offset, l.occlusion_offset, l.total_len),
                         (64, 0, 128, 192))
        l = response_layout(5, 3, Outputs.ALL | Outputs.DEPTH)
        self.assertEqual((l.occlusion_offset, l.depth_offset, l.total_len), (192, 256, 320))
        l = response_layout(5, 3, Outputs.DEPTH)
        self.assertEqual((l.disparity_offset, l.depth_offset, l.total_len), (0, 64, 128))
        self.assertEqual(response_layout(640, 480, 7).depth_offset, 0)
        for bad in (0, 16, 0x81):
            with self.assertRaises(ValueError):
                response_layout(5, 3, bad)

    def test_request_layouts(self):
        l = request_layout(5, 3, PixelFormat.RGB8)
        self.assertEqual((l.row_stride, l.left_offset, l.right_offset, l.payload_len),
                         (15, 0, 64, 64 + 45))
        self.assertEqual(l.image_extent, 45)
        l = request_layout(64, 2, PixelFormat.GRAY8, row_stride=100)
        self.assertEqual((l.right_offset, l.payload_len), (256, 456))
        with self.assertRaises(ValueError):
            request_layout(5, 3, PixelFormat.RGB8, row_stride=14)
        with self.assertRaises(ValueError):
            request_layout(0, 3, PixelFormat.GRAY8)


class Options(unittest.TestCase):
    def test_options_on_the_wire(self):
        h = RequestHeader()
        h.reset(1)
        _apply_options(
            h,
            outputs="disparity, occlusion",
            engine="sgm",
            refinement_iterations=2,
            allow_negative_disparity=True,
            preview=True,
            preview_scale=2,
            min_disparity=-16,
            max_disparity=48,
            fallback=True,
            memory_budget=(1 << 20) + 1,
            tiling=3,
            capture_timestamp_ns=5,
            deadline_ns=9,
            rig=700,
        )
        self.assertEqual(
            (h.outputs, h.engine, h.refinement_iterations, h.allow_negative_disparity),
            (5, 2, 2, 1),
        )
        self.assertEqual((h.preview, h.preview_scale, h.min_disparity, h.max_disparity),
                         (1, 2, -16, 48))
        self.assertEqual((h.fallback, h.memory_budget_mib, h.tiling), (1, 2, 3))
        self.assertEqual((h.capture_timestamp_ns, h.deadline_ns, h.rig), (5, 9, 700))
        _apply_options(h, outputs="all, depth", rig=65535)
        self.assertEqual((h.outputs, h.rig), (15, 65535))
        # Depth without a rig goes out as asked: the daemon refuses it.
        _apply_options(h, outputs=Outputs.DEPTH, rig=0)
        self.assertEqual((h.outputs, h.rig), (8, 0))
        _apply_options(h)
        self.assertEqual((h.outputs, h.engine, h.refinement_iterations, h.preview), (7, 0, 255, 0))
        self.assertEqual((h.memory_budget_mib, h.deadline_ns, h.preview_scale, h.rig), (0, 0, 0, 0))

    def test_bad_options_are_refused_before_sending(self):
        h = RequestHeader()
        for bad in (
            {"outputs": 0},
            {"outputs": 16},
            {"outputs": "height"},
            {"engine": "census"},
            {"engine": 7},
            {"refinement_iterations": 4},
            {"refinement_iterations": 1.5},
            {"preview_scale": 3},
            {"min_disparity": 40000},
            {"max_disparity": -40000},
            {"memory_budget": 0},
            {"tiling": 65},
            {"deadline": -1.0},
            {"deadline": 1.0, "deadline_ns": 5},
            {"rig": -1},
            {"rig": 65536},
            {"rig": 1.5},
            {"rig": "bench"},
            {"rig": True},
        ):
            with self.assertRaises(s2m2.InvalidOption, msg=repr(bad)):
                _apply_options(h, **bad)

    def test_images(self):
        gray = np.zeros((4, 6), np.uint8)
        rgb = np.zeros((4, 6, 3), np.uint8)
        self.assertEqual(_image_format(gray, gray, None), (PixelFormat.GRAY8, (4, 6)))
        self.assertEqual(_image_format(rgb, rgb, None), (PixelFormat.RGB8, (4, 6)))
        self.assertEqual(_image_format(rgb, rgb, PixelFormat.BGR8)[0], PixelFormat.BGR8)
        for left, right, fmt in (
            (rgb, gray, None),
            (rgb.astype(np.float32), rgb.astype(np.float32), None),
            (np.zeros((4, 6, 4), np.uint8), np.zeros((4, 6, 4), np.uint8), None),
            (gray, gray, PixelFormat.RGB8),
            (rgb, rgb, 9),
            ([[0]], [[0]], None),
        ):
            with self.assertRaises(s2m2.InvalidOption):
                _image_format(left, right, fmt)


class Answers(unittest.TestCase):
    def answer(self, status, reason=0, scale=1, size=(8, 6), version=5):
        h = ResponseHeader()
        h.magic, h.version, h.request_id = s2m2.PROTOCOL_MAGIC, version, 3
        h.status, h.reason, h.scale = int(status), int(reason), scale
        h.width, h.height = size
        return h

    def test_refusals_raise_their_exception(self):
        cases = [
            (Status.INVALID_REQUEST, Reason.PAYLOAD_TOO_SHORT, s2m2.InvalidRequest),
            (Status.INVALID_REQUEST, Reason.BUDGET_TOO_SMALL, s2m2.BudgetTooSmall),
            (Status.OVERLOADED, 0, s2m2.Overloaded),
            (Status.EXPIRED, 0, s2m2.Expired),
            (Status.ENGINE_ERROR, 0, s2m2.EngineError),
            (Status.SHUTTING_DOWN, 0, s2m2.ShuttingDown),
            (Status.DROPPED, 0, s2m2.Dropped),
        ]
        for status, reason, exc in cases:
            with self.assertRaises(exc) as caught:
                _check_answer(self.answer(status, reason, scale=0, size=(0, 0)), (8, 6))
            self.assertIsInstance(caught.exception, s2m2.Rejected)
            self.assertEqual(caught.exception.status, status)
            self.assertEqual(caught.exception.request_id, 3)
            if reason:
                self.assertEqual(caught.exception.reason, reason)
                self.assertEqual(caught.exception.reason_name, Reason(reason).wire_name)
        with self.assertRaises(s2m2.InvalidRequest) as caught:
            _check_answer(self.answer(Status.INVALID_REQUEST, 99, scale=0, size=(0, 0)), (8, 6))
        self.assertEqual(caught.exception.reason_code, 99)

    def test_answers_with_planes_have_the_request_size(self):
        _check_answer(self.answer(Status.OK), (8, 6))
        _check_answer(self.answer(Status.PREVIEW, scale=4, size=(2, 2)), (8, 6))
        for h in (
            self.answer(Status.OK, scale=2),
            self.answer(Status.OK, size=(8, 5)),
            self.answer(Status.PREVIEW, scale=4, size=(2, 1)),
            self.answer(99),
        ):
            with self.assertRaises(s2m2.MalformedResponse):
                _check_answer(h, (8, 6))
        bad_version = self.answer(Status.OK)
        bad_version.version = 9
        with self.assertRaises(s2m2.MalformedResponse):
            _check_answer(bad_version, (8, 6))

    def test_older_responses_are_read_without_depth(self):
        for version in (3, 4, 5):
            h = self.answer(Status.OK, version=version)
            _check_answer(h, (8, 6))
            h.timings.depth_offset, h.rectified = 64, 1
            depth = version >= 5
            self.assertEqual(h.depth_offset, 64 if depth else 0, version)
            self.assertEqual(h.is_rectified, depth, version)
        h = self.answer(Status.OK, version=6)
        with self.assertRaises(s2m2.MalformedResponse):
            _check_answer(h, (8, 6))

    def test_plane_offsets_are_checked_with_depth(self):
        h = self.answer(Status.OK, size=(5, 3))
        h.disparity_offset, h.timings.depth_offset = 64, 128
        _check_planes(h, 192)
        with self.assertRaises(s2m2.MalformedResponse):
            _check_planes(h, 191)
        h.timings.depth_offset = 192
        with self.assertRaises(s2m2.MalformedResponse):
            _check_planes(h, 1024)
        # Version 4: the slot is no offset, so only disparity is there.
        h.version = 4
        _check_planes(h, 128)

    def test_a_timeout_is_a_timeout_error(self):
        self.assertTrue(issubclass(s2m2.Timeout, TimeoutError))
        self.assertTrue(issubclass(s2m2.InvalidOption, ValueError))


if __name__ == "__main__":
    unittest.main()
