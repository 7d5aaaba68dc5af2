"""The wire contract of ``s2m2d`` (protocol version 5): headers, codes, layouts.

Everything here mirrors ``schemas/README.md``. The two user headers are
``ctypes.Structure`` subclasses with the field order of the C declaration;
ctypes' natural alignment gives the documented offsets, and the sizes are
checked when this module is imported.
"""

from __future__ import annotations

import ctypes
import enum
from dataclasses import dataclass
from typing import Optional

#: ``u32::from_le_bytes(*b"S2M2")``: the first field of both headers.
PROTOCOL_MAGIC = 0x324D3253
#: The version this package writes into its requests.
PROTOCOL_VERSION = 5
#: The oldest version a response may carry and still be read (versions 3
#: and 4 have no depth plane and no ``rectified``: read as absent and 0).
MIN_PROTOCOL_VERSION = 3
#: The first version with rigs, the depth plane and ``rectified``.
RIG_PROTOCOL_VERSION = 5
#: ``rig``: no rig (the pair is rectified already, no depth).
RIG_NONE = 0
MAX_RIG_ID = 0xFFFF
#: Alignment of the payload start and of every plane offset.
PAYLOAD_ALIGNMENT = 64
#: Byte offset of the first plane in a response payload.
PLANES_START = 64

#: ``refinement_iterations``: the daemon's configured default.
ITERATIONS_DAEMON_DEFAULT = 255
#: Largest explicit ``refinement_iterations``.
MAX_REFINEMENT_ITERATIONS = 3
#: ``tiling``: the planner decides; explicit values are 1..=64.
TILING_AUTO = 0
MAX_TILING_STRIPS = 64
#: ``preview_scale``: the default (4).
PREVIEW_SCALE_AUTO = 0
#: ``memory_budget_mib``: the daemon's budget.
MEMORY_BUDGET_DAEMON = 0
#: Widest classical disparity range, ``max - min``.
MAX_DISPARITY_SPAN = 4096

DEFAULT_SERVICE_BASE = "s2m2"
DEFAULT_IPC_PREFIX = "iox2_"

REQUEST_HEADER_SIZE = 80
RESPONSE_HEADER_SIZE = 256
TIMINGS_SIZE = 104
HEADER_ALIGN = 8
DEVICE_FIELD_SIZE = 64
STAGE_COUNT = 8


def request_service_name(base: str) -> str:
    """The request-response service: ``{base}/depth``."""
    return f"{base}/depth"


def request_event_service_name(base: str) -> str:
    """The event clients notify after sending: ``{base}/depth/request-event``."""
    return f"{base}/depth/request-event"


def response_event_service_name(base: str) -> str:
    """The event the daemon notifies after answering: ``{base}/depth/response-event``."""
    return f"{base}/depth/response-event"


class _Code(enum.IntEnum):
    """A wire code: an ``int`` that prints as its wire name."""

    @property
    def wire_name(self) -> str:
        """The name the Rust side and the daemon's messages use (``invalid-request``)."""
        return self.name.lower().replace("_", "-")

    def __str__(self) -> str:
        return self.wire_name


class PixelFormat(_Code):
    """``pixel_format`` (u16 since version 5, u32 before)."""

    RGB8 = 1
    GRAY8 = 2
    BGR8 = 3

    @property
    def bytes_per_pixel(self) -> int:
        return 1 if self is PixelFormat.GRAY8 else 3


class Status(_Code):
    """``status`` (u32) of a response."""

    OK = 1
    PREVIEW = 2
    INVALID_REQUEST = 3
    OVERLOADED = 4
    EXPIRED = 5
    ENGINE_ERROR = 6
    SHUTTING_DOWN = 7
    DROPPED = 8


class Reason(_Code):
    """``reason`` (u32) of an ``INVALID_REQUEST`` response; 0 on the wire = none."""

    BAD_MAGIC = 1
    BAD_VERSION = 2
    ZERO_SIZE = 3
    UNKNOWN_PIXEL_FORMAT = 4
    FRAME_TOO_LARGE = 5
    STRIDE_TOO_SMALL = 6
    OFFSET_OUT_OF_RANGE = 7
    PAYLOAD_TOO_SHORT = 8
    IMAGES_OVERLAP = 9
    BAD_OPTIONS = 10
    BUDGET_TOO_SMALL = 11
    BUDGET_ABOVE_LIMIT = 12
    UNKNOWN_ENGINE = 13
    ENGINE_UNAVAILABLE = 14
    BAD_DISPARITY_RANGE = 15
    DEPTH_WITHOUT_RIG = 16
    UNKNOWN_RIG = 17
    RIG_SIZE_MISMATCH = 18


class Engine(_Code):
    """``engine`` (u8). In a request 0 means the daemon's default; in a
    response 0 means no engine ran."""

    DEFAULT = 0
    S2M2 = 1
    CLASSICAL = 2


class BackendKind(_Code):
    """``backend`` (u32) of a response; 0 = no engine ran."""

    NONE = 0
    CPU = 1
    WGPU = 2


class Stage(_Code):
    """Index into ``timings.stages_ns``."""

    FEATURES = 0
    PYRAMID = 1
    TRANSFORMER = 2
    GLOBAL_MATCHING = 3
    GLOBAL_REFINEMENT = 4
    LOCAL_REFINEMENT = 5
    UPSAMPLING = 6
    SPARE = 7

    @property
    def wire_name(self) -> str:
        """As the Rust side names stages: ``global_matching``."""
        return self.name.lower()


class Outputs(enum.IntFlag):
    """``outputs`` (u8): the planes a request asks for. ``ALL`` is the
    three planes of the matcher; ``DEPTH`` (version 5) needs a rig."""

    DISPARITY = 1
    CONFIDENCE = 2
    OCCLUSION = 4
    DEPTH = 8
    ALL = 7


#: Every bit ``outputs`` may carry.
OUTPUTS_MASK = 15


class Timings(ctypes.Structure):
    """``S2m2Timings``, 104 bytes: daemon-side nanoseconds, 0 = not measured."""

    _fields_ = [
        ("queue_wait_ns", ctypes.c_uint64),
        ("upload_ns", ctypes.c_uint64),
        ("stages_ns", ctypes.c_uint64 * STAGE_COUNT),
        # Not a time: the depth plane's byte offset, 0 = absent (version 5;
        # versions 3 and 4 call it ``tiling_merge_ns``, always 0).
        ("depth_offset", ctypes.c_uint64),
        ("download_ns", ctypes.c_uint64),
        ("total_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "S2m2Timings"


class RequestHeader(ctypes.Structure):
    """``S2m2RequestHeader``, 80 bytes, alignment 8 (protocol version 5:
    ``pixel_format`` u16 and ``rig`` u16 where versions 3 and 4 have one
    ``pixel_format`` u32)."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("request_id", ctypes.c_uint64),
        ("capture_timestamp_ns", ctypes.c_uint64),
        ("deadline_ns", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("row_stride", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint16),
        ("rig", ctypes.c_uint16),
        ("left_offset", ctypes.c_uint64),
        ("right_offset", ctypes.c_uint64),
        ("tiling", ctypes.c_uint8),
        ("fallback", ctypes.c_uint8),
        ("min_disparity", ctypes.c_int16),
        ("outputs", ctypes.c_uint8),
        ("preview", ctypes.c_uint8),
        ("allow_negative_disparity", ctypes.c_uint8),
        ("refinement_iterations", ctypes.c_uint8),
        ("memory_budget_mib", ctypes.c_uint32),
        ("preview_scale", ctypes.c_uint8),
        ("engine", ctypes.c_uint8),
        ("max_disparity", ctypes.c_int16),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name the daemon's service stores."""
        return "S2m2RequestHeader"

    def reset(self, request_id: int = 0) -> None:
        """Every field to its default: magic, version 5, all three planes, the
        daemon's iterations, budget, tiling, preview scale and engine; no
        rig, no geometry (width, height and offsets 0)."""
        ctypes.memset(ctypes.addressof(self), 0, ctypes.sizeof(self))
        self.magic = PROTOCOL_MAGIC
        self.version = PROTOCOL_VERSION
        self.request_id = request_id
        self.outputs = int(Outputs.ALL)
        self.refinement_iterations = ITERATIONS_DAEMON_DEFAULT


class ResponseHeader(ctypes.Structure):
    """``S2m2ResponseHeader``, 256 bytes, alignment 8."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("request_id", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("reason", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("disparity_offset", ctypes.c_uint64),
        ("confidence_offset", ctypes.c_uint64),
        ("occlusion_offset", ctypes.c_uint64),
        ("model_channels", ctypes.c_uint32),
        ("model_blocks", ctypes.c_uint32),
        ("backend", ctypes.c_uint32),
        ("scale", ctypes.c_uint32),
        ("timings", Timings),
        ("device", ctypes.c_uint8 * DEVICE_FIELD_SIZE),
        ("memory_bytes", ctypes.c_uint64),
        ("units", ctypes.c_uint32),
        ("engine", ctypes.c_uint8),
        ("fallback", ctypes.c_uint8),
        ("rectified", ctypes.c_uint8),
        ("reserved1", ctypes.c_uint8),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 type name the daemon's service stores."""
        return "S2m2ResponseHeader"

    @property
    def depth_offset(self) -> int:
        """The depth plane's byte offset, 0 = absent (always 0 below version 5)."""
        return self.timings.depth_offset if self.version >= RIG_PROTOCOL_VERSION else 0

    @property
    def is_rectified(self) -> bool:
        """The daemon rectified the pair with the rig's raw calibration (version 5)."""
        return self.version >= RIG_PROTOCOL_VERSION and self.rectified == 1


def _check_layout() -> None:
    for struct, size in (
        (Timings, TIMINGS_SIZE),
        (RequestHeader, REQUEST_HEADER_SIZE),
        (ResponseHeader, RESPONSE_HEADER_SIZE),
    ):
        if ctypes.sizeof(struct) != size:
            raise ImportError(
                f"{struct.type_name()} is {ctypes.sizeof(struct)} bytes here, the wire "
                f"needs {size}: this platform's ctypes does not lay it out as C does"
            )
    for struct in (RequestHeader, ResponseHeader):
        if ctypes.alignment(struct) != HEADER_ALIGN:
            raise ImportError(
                f"{struct.type_name()} has alignment {ctypes.alignment(struct)}, "
                f"the wire needs {HEADER_ALIGN}"
            )


_check_layout()


def _round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


@dataclass(frozen=True)
class ResponseLayout:
    """Where the planes of a response lie (``response_layout`` in the schema)."""

    width: int
    height: int
    plane_len: int
    total_len: int
    disparity_offset: int
    confidence_offset: int
    occlusion_offset: int
    depth_offset: int = 0


def response_layout(width: int, height: int, outputs: int) -> ResponseLayout:
    """The payload layout of a response with the planes in ``outputs``:
    64 reserved bytes, then each requested plane (disparity, confidence,
    occlusion, depth) at the next multiple of 64."""
    if width <= 0 or height <= 0:
        raise ValueError(f"a response layout of {width}x{height}")
    if outputs == 0 or outputs & ~OUTPUTS_MASK:
        raise ValueError(f"outputs {outputs:#x}: non-zero, bits 1, 2, 4 and 8 only")
    plane_len = width * height * 4
    padded = _round_up(plane_len, PAYLOAD_ALIGNMENT)
    cursor = PLANES_START
    offsets = []
    for bit in (Outputs.DISPARITY, Outputs.CONFIDENCE, Outputs.OCCLUSION, Outputs.DEPTH):
        if outputs & bit:
            offsets.append(cursor)
            cursor += padded
        else:
            offsets.append(0)
    return ResponseLayout(width, height, plane_len, cursor, *offsets)


@dataclass(frozen=True)
class RequestLayout:
    """Where two images lie in a request payload."""

    width: int
    height: int
    pixel_format: PixelFormat
    row_stride: int
    left_offset: int
    right_offset: int
    payload_len: int

    @property
    def image_extent(self) -> int:
        """Bytes from an image's first pixel to its last: ``row_stride·(h−1) + w·bpp``."""
        return self.row_stride * (self.height - 1) + self.width * self.pixel_format.bytes_per_pixel


def request_layout(
    width: int,
    height: int,
    pixel_format: PixelFormat,
    row_stride: Optional[int] = None,
) -> RequestLayout:
    """Two images one after the other: the left at offset 0, the right at the
    next multiple of 64 after the left's last row, each row ``row_stride``
    bytes apart (default: packed, ``width · bpp``)."""
    pixel_format = PixelFormat(pixel_format)
    if width <= 0 or height <= 0:
        raise ValueError(f"a frame of {width}x{height}: both must be positive")
    if width > 0xFFFFFFFF or height > 0xFFFFFFFF:
        raise ValueError(f"a frame of {width}x{height} does not fit the header's u32 fields")
    packed = width * pixel_format.bytes_per_pixel
    stride = packed if row_stride is None else int(row_stride)
    if stride < packed:
        raise ValueError(f"row_stride {stride} < width · bpp = {packed}")
    if stride > 0xFFFFFFFF:
        raise ValueError(f"row_stride {stride} does not fit the header's u32 field")
    image = stride * height
    right = _round_up(image, PAYLOAD_ALIGNMENT)
    return RequestLayout(width, height, pixel_format, stride, 0, right, right + image)


def decode_device(raw: ctypes.Array) -> str:
    """The NUL-padded UTF-8 ``device`` field as text."""
    data = bytes(raw).split(b"\0", 1)[0]
    return data.decode("utf-8", errors="replace")
