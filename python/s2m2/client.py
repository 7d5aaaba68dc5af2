"""A client of the ``s2m2d`` depth service over iceoryx2 shared memory.

The images are written straight into a loaned request, and the planes of
the answer are read in place from the daemon's response: no copy between
the two processes in either direction.
"""

from __future__ import annotations

import ctypes
import inspect
import itertools
import os
import threading
import time
from dataclasses import dataclass
from typing import Dict, Iterator, Optional, Tuple, Union

import iceoryx2 as iox2
import numpy as np

from . import errors
from .errors import (
    BudgetTooSmall,
    Disconnected,
    InvalidOption,
    IpcError,
    MalformedResponse,
    NoDaemon,
    ProtocolMismatch,
    RequestFinished,
    S2m2Error,
    Timeout,
    TooManyClients,
    TooManyInFlight,
)
from .wire import (
    DEFAULT_IPC_PREFIX,
    DEFAULT_SERVICE_BASE,
    ITERATIONS_DAEMON_DEFAULT,
    MAX_REFINEMENT_ITERATIONS,
    MAX_RIG_ID,
    MAX_TILING_STRIPS,
    MIN_PROTOCOL_VERSION,
    OUTPUTS_MASK,
    PAYLOAD_ALIGNMENT,
    PREVIEW_SCALE_AUTO,
    PROTOCOL_MAGIC,
    PROTOCOL_VERSION,
    RIG_NONE,
    BackendKind,
    Engine,
    Outputs,
    PixelFormat,
    Reason,
    RequestHeader,
    RequestLayout,
    ResponseHeader,
    Stage,
    Status,
    decode_device,
    request_event_service_name,
    request_layout,
    request_service_name,
    response_event_service_name,
    response_layout,
)

#: Seconds :meth:`Client.infer` and :meth:`Request.submit` wait by default.
DEFAULT_TIMEOUT = 60.0
#: Longest single sleep on the listener: a response is found even if its
#: wake-up was lost (for instance when the daemon died between the two).
_MAX_SLEEP = 0.1
#: Size of the client port's first request segment; it grows by powers of
#: two for larger frames.
DEFAULT_INITIAL_REQUEST_BYTES = 4 << 20

#: Every exception the iceoryx2 bindings raise.
_IOX2_ERRORS: Tuple[type, ...] = tuple(
    cls for cls in vars(iox2).values() if isinstance(cls, type) and issubclass(cls, Exception)
)

#: Default of ``timeout`` in :meth:`Pending.next` and :meth:`Pending.wait`:
#: the pending request's own :attr:`Pending.timeout`.
_PENDING_TIMEOUT: object = object()

_port_numbers = itertools.count()
_port_numbers_lock = threading.Lock()


def _next_port_name() -> str:
    with _port_numbers_lock:
        n = next(_port_numbers)
    return f"py{os.getpid()}-{n}"


def _detail(e: BaseException) -> str:
    text = str(e)
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _monotonic_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def _duration(seconds: float) -> "iox2.Duration":
    return iox2.Duration.from_secs_f64(max(0.0, seconds))


# -- options -----------------------------------------------------------------

_ENGINE_NAMES = {
    "default": Engine.DEFAULT,
    "auto": Engine.DEFAULT,
    "s2m2": Engine.S2M2,
    "network": Engine.S2M2,
    "classical": Engine.CLASSICAL,
    "sgm": Engine.CLASSICAL,
}


def _engine(value: Union[None, str, int, Engine]) -> Engine:
    if value is None:
        return Engine.DEFAULT
    if isinstance(value, str):
        try:
            return _ENGINE_NAMES[value.strip().lower()]
        except KeyError:
            raise InvalidOption(
                f"unknown engine {value!r}: expected default, s2m2 or classical"
            ) from None
    try:
        return Engine(int(value))
    except ValueError:
        raise InvalidOption(f"unknown engine code {value!r}") from None


def _outputs(value: Union[int, str, Outputs]) -> int:
    if isinstance(value, str):
        bits = 0
        for part in value.replace("|", ",").split(","):
            name = part.strip().upper()
            if not name:
                continue
            try:
                bits |= int(Outputs[name])
            except KeyError:
                raise InvalidOption(
                    f"unknown output {part.strip()!r}: expected disparity, confidence, occlusion, "
                    "depth or all"
                ) from None
        value = bits
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidOption(f"outputs must be Outputs flags, an int or names, not {value!r}")
    bits = int(value)
    if bits == 0 or bits & ~OUTPUTS_MASK:
        raise InvalidOption(
            f"outputs {bits:#x}: non-zero, of DISPARITY | CONFIDENCE | OCCLUSION | DEPTH"
        )
    return bits


def _int_in(name: str, value: object, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidOption(f"{name} must be an integer, not {type(value).__name__}")
    value = int(value)
    if not low <= value <= high:
        raise InvalidOption(f"{name} {value} is outside {low}..={high}")
    return value


def _apply_options(
    h: RequestHeader,
    *,
    outputs: Union[int, str, Outputs] = Outputs.ALL,
    engine: Union[None, str, int, Engine] = None,
    refinement_iterations: Optional[int] = None,
    allow_negative_disparity: bool = False,
    preview: bool = False,
    preview_scale: Optional[int] = None,
    min_disparity: int = 0,
    max_disparity: int = 0,
    fallback: bool = False,
    deadline: Optional[float] = None,
    deadline_ns: Optional[int] = None,
    capture_timestamp_ns: int = 0,
    memory_budget: Optional[int] = None,
    tiling: int = 0,
    rig: Optional[int] = None,
) -> None:
    """Writes the request options into a header (its geometry stays)."""
    h.outputs = _outputs(outputs)
    # DEPTH without a rig is left to the daemon, which refuses it with
    # ``Reason.DEPTH_WITHOUT_RIG``, as it decides unknown rigs and sizes.
    h.rig = RIG_NONE if rig is None else _int_in("rig", rig, RIG_NONE, MAX_RIG_ID)
    h.engine = int(_engine(engine))
    if refinement_iterations is None:
        h.refinement_iterations = ITERATIONS_DAEMON_DEFAULT
    else:
        h.refinement_iterations = _int_in(
            "refinement_iterations", refinement_iterations, 0, MAX_REFINEMENT_ITERATIONS
        )
    h.allow_negative_disparity = 1 if allow_negative_disparity else 0
    h.preview = 1 if preview else 0
    if preview_scale is None:
        h.preview_scale = PREVIEW_SCALE_AUTO
    elif preview_scale in (2, 4):
        h.preview_scale = int(preview_scale)
    else:
        raise InvalidOption(f"preview_scale {preview_scale!r}: 2, 4 or None (the default, 4)")
    h.min_disparity = _int_in("min_disparity", min_disparity, -(1 << 15), (1 << 15) - 1)
    h.max_disparity = _int_in("max_disparity", max_disparity, -(1 << 15), (1 << 15) - 1)
    h.fallback = 1 if fallback else 0
    if deadline is not None and deadline_ns is not None:
        raise InvalidOption("give deadline (seconds from now) or deadline_ns, not both")
    if deadline is not None:
        if isinstance(deadline, bool) or not isinstance(deadline, (int, float)):
            raise InvalidOption(f"deadline must be seconds, not {type(deadline).__name__}")
        if deadline < 0:
            raise InvalidOption(f"deadline {deadline} s is negative")
        h.deadline_ns = min(_monotonic_ns() + int(deadline * 1e9), (1 << 64) - 1)
    elif deadline_ns is not None:
        h.deadline_ns = _int_in("deadline_ns", deadline_ns, 0, (1 << 64) - 1)
    else:
        h.deadline_ns = 0
    h.capture_timestamp_ns = _int_in("capture_timestamp_ns", capture_timestamp_ns, 0, (1 << 64) - 1)
    if memory_budget is None:
        h.memory_budget_mib = 0
    else:
        budget = _int_in("memory_budget", memory_budget, 1, ((1 << 32) - 1) << 20)
        h.memory_budget_mib = -(-budget // (1 << 20))
    h.tiling = _int_in("tiling", tiling, 0, MAX_TILING_STRIPS)


#: The keyword arguments :func:`_apply_options` takes.
_OPTIONS = frozenset(inspect.signature(_apply_options).parameters) - {"h"}


# -- results -----------------------------------------------------------------


@dataclass(frozen=True)
class StageTimings:
    """The daemon's timings of one answer, nanoseconds (0 = not measured)."""

    queue_wait_ns: int
    upload_ns: int
    stages_ns: Dict[str, int]
    download_ns: int
    total_ns: int

    @classmethod
    def from_header(cls, h: ResponseHeader) -> "StageTimings":
        t = h.timings
        return cls(
            queue_wait_ns=t.queue_wait_ns,
            upload_ns=t.upload_ns,
            stages_ns={stage.name.lower(): t.stages_ns[stage] for stage in Stage},
            download_ns=t.download_ns,
            total_ns=t.total_ns,
        )

    @property
    def compute_ns(self) -> int:
        """The network's input step plus every stage."""
        return self.upload_ns + sum(self.stages_ns.values())


class _Loan:
    """Owns one iceoryx2 sample (a response, or a request before it is
    sent). The numpy arrays over its memory reference it, so the memory is
    not handed back while an array exists; :meth:`release` hands it back
    at once."""

    __slots__ = ("sample",)

    def __init__(self, sample: object) -> None:
        self.sample = sample

    def release(self) -> None:
        sample, self.sample = self.sample, None
        if sample is not None:
            sample.delete()  # type: ignore[attr-defined]


def _view(loan: _Loan, ptr: int, length: int) -> ctypes.Array:
    """``length`` bytes at ``ptr`` as a ctypes array that keeps ``loan`` alive."""
    buffer = (ctypes.c_uint8 * length).from_address(ptr)
    buffer._s2m2_loan = loan  # type: ignore[attr-defined]
    return buffer


class Result:
    """One answer with planes (status ``OK`` or ``PREVIEW``).

    ``disparity``, ``confidence``, ``occlusion`` and ``depth`` are read-only float32
    ``height × width`` arrays that are **views into the daemon's response
    in shared memory** (``None`` for a plane not asked for). They stay valid
    while this object — or any of the arrays, which keep it referenced — is
    alive, **until** :meth:`release` is called (or the ``with`` block that
    holds it ends): then the memory goes back to the daemon, which reuses it
    for later answers, and the arrays must no longer be read. Copy a plane
    (``result.disparity.copy()``) to keep it beyond that. Everything else
    (status, timings, header) is a copy and stays valid.
    """

    def __init__(self, response: "iox2.Response", header: ResponseHeader, round_trip: float) -> None:
        self._loan = _Loan(response)
        self.header: ResponseHeader = header
        #: Seconds from sending the request to receiving this answer, as
        #: this process saw it.
        self.round_trip: float = round_trip
        self.timings: StageTimings = StageTimings.from_header(header)
        payload = response.payload()
        ptr, length = int(payload.as_ptr()), int(payload.len())
        if ptr % 4:
            raise MalformedResponse(f"response payload at {ptr:#x} is not 4-byte aligned")
        self._planes: Dict[str, Optional[np.ndarray]] = {}
        buffer = _view(self._loan, ptr, length) if length else None
        n = header.width * header.height
        for name, offset in (
            ("disparity", header.disparity_offset),
            ("confidence", header.confidence_offset),
            ("occlusion", header.occlusion_offset),
            ("depth", header.depth_offset),
        ):
            if offset == 0 or buffer is None:
                self._planes[name] = None
                continue
            plane = np.frombuffer(buffer, dtype=np.float32, count=n, offset=offset)
            plane = plane.reshape(header.height, header.width)
            plane.flags.writeable = False
            self._planes[name] = plane

    # The planes.
    @property
    def disparity(self) -> Optional[np.ndarray]:
        """Disparity, pixels of the left image (of the preview for a
        ``PREVIEW``: multiply by ``scale``); a view into shared memory."""
        return self._plane("disparity")

    @property
    def confidence(self) -> Optional[np.ndarray]:
        """Confidence in 0..1; a view into shared memory."""
        return self._plane("confidence")

    @property
    def occlusion(self) -> Optional[np.ndarray]:
        """Visibility in 0..1 (near 1 = visible); a view into shared memory."""
        return self._plane("occlusion")

    @property
    def depth(self) -> Optional[np.ndarray]:
        """Depth along the (rectified) left camera's axis, metres; 0 where
        there is none (no match, or confidence below the rig's
        ``min_confidence``). Present when ``Outputs.DEPTH`` was asked for
        with a ``rig``; a view into shared memory."""
        return self._plane("depth")

    def _plane(self, name: str) -> Optional[np.ndarray]:
        if self._loan.sample is None:
            raise S2m2Error(f"the {name} plane was released with its result")
        return self._planes[name]

    # The decoded header.
    @property
    def status(self) -> Status:
        return Status(self.header.status)

    @property
    def is_preview(self) -> bool:
        return self.header.status == Status.PREVIEW

    @property
    def request_id(self) -> int:
        return self.header.request_id

    @property
    def width(self) -> int:
        return self.header.width

    @property
    def height(self) -> int:
        return self.header.height

    @property
    def scale(self) -> int:
        """1 for the final answer, 2 or 4 for a preview."""
        return self.header.scale

    @property
    def engine(self) -> Optional[Engine]:
        """The engine that computed the planes (``None`` from a protocol-3 daemon)."""
        return Engine(self.header.engine) if self.header.engine in (1, 2) else None

    @property
    def rectified(self) -> bool:
        """The daemon rectified the pair with the rig's raw calibration
        before matching: the planes lie in the rectified left image."""
        return self.header.is_rectified

    @property
    def is_fallback(self) -> bool:
        """The classical engine answered because the network could not meet the deadline."""
        return self.header.fallback == 1

    @property
    def backend(self) -> Union[BackendKind, int]:
        try:
            return BackendKind(self.header.backend)
        except ValueError:
            return self.header.backend

    @property
    def device(self) -> str:
        """The device that computed the answer, e.g. ``cpu (2 threads)``."""
        return decode_device(self.header.device)

    @property
    def units(self) -> int:
        """Work units the daemon ran this pass as."""
        return self.header.units

    @property
    def memory_bytes(self) -> int:
        """The planner's predicted peak working memory of this pass, bytes."""
        return self.header.memory_bytes

    @property
    def model(self) -> Tuple[int, int]:
        """(channels, blocks) of the network that answered; (0, 0) for the classical engine."""
        return (self.header.model_channels, self.header.model_blocks)

    # Lifetime.
    @property
    def released(self) -> bool:
        return self._loan.sample is None

    def release(self) -> None:
        """Hands the response memory back to the daemon now. The plane arrays
        must not be read afterwards. Idempotent."""
        self._loan.release()

    def __enter__(self) -> "Result":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __repr__(self) -> str:
        state = "released" if self.released else "held"
        return (
            f"<s2m2.Result request {self.request_id} {self.status.wire_name} "
            f"{self.width}x{self.height} scale {self.scale} {state}>"
        )


def _copy_header(response: "iox2.Response") -> ResponseHeader:
    return ResponseHeader.from_buffer_copy(
        ctypes.string_at(int(response.user_header_ptr), ctypes.sizeof(ResponseHeader))
    )


def _check_answer(h: ResponseHeader, request_size: Tuple[int, int]) -> None:
    """Raises the exception of a refusal, or ``MalformedResponse`` for a
    header that breaks the protocol; returns for an answer with planes."""
    if h.magic != PROTOCOL_MAGIC or not MIN_PROTOCOL_VERSION <= h.version <= PROTOCOL_VERSION:
        raise MalformedResponse(f"magic {h.magic:#x} version {h.version}")
    try:
        status = Status(h.status)
    except ValueError:
        raise MalformedResponse(f"unknown status code {h.status}") from None
    if status not in (Status.OK, Status.PREVIEW):
        reason: Optional[Union[Reason, int]] = None
        if h.reason != 0:
            try:
                reason = Reason(h.reason)
            except ValueError:
                reason = h.reason
        if status is Status.INVALID_REQUEST and reason is Reason.BUDGET_TOO_SMALL:
            raise BudgetTooSmall(h.request_id, h.memory_bytes, header=h)
        raise errors.REJECTIONS[status](h.request_id, status, reason, header=h)
    rw, rh = request_size
    if status is Status.OK and h.scale == 1:
        expected = (rw, rh)
    elif status is Status.PREVIEW and h.scale in (2, 4):
        expected = (-(-rw // h.scale), -(-rh // h.scale))
    else:
        raise MalformedResponse(f"{status.wire_name} response with scale {h.scale}")
    if (h.width, h.height) != expected:
        raise MalformedResponse(
            f"{status.wire_name} planes of {h.width}x{h.height} (scale {h.scale}) for a "
            f"{rw}x{rh} request, expected {expected[0]}x{expected[1]}"
        )


def _check_planes(h: ResponseHeader, payload_len: int) -> None:
    outputs = 0
    for bit, offset in (
        (Outputs.DISPARITY, h.disparity_offset),
        (Outputs.CONFIDENCE, h.confidence_offset),
        (Outputs.OCCLUSION, h.occlusion_offset),
        (Outputs.DEPTH, h.depth_offset),
    ):
        if offset:
            outputs |= int(bit)
    if not outputs:
        raise MalformedResponse("an answer with planes that names none")
    layout = response_layout(h.width, h.height, outputs)
    for name, got, expected in (
        ("disparity", h.disparity_offset, layout.disparity_offset),
        ("confidence", h.confidence_offset, layout.confidence_offset),
        ("occlusion", h.occlusion_offset, layout.occlusion_offset),
        ("depth", h.depth_offset, layout.depth_offset),
    ):
        if got != expected:
            raise MalformedResponse(f"{name} plane at offset {got}, expected {expected}")
    if payload_len < layout.total_len:
        raise MalformedResponse(
            f"payload of {payload_len} bytes for {h.width}x{h.height} planes "
            f"({layout.total_len} needed)"
        )


# -- requests ----------------------------------------------------------------


class Pending:
    """A sent request. Iterate over it for its answers — the preview, if one
    was asked for, then the final answer::

        for result in pending:
            ...

    A final status other than ``OK`` raises its :class:`~s2m2.Rejected`
    subclass; no answer within the timeout raises :class:`~s2m2.Timeout`.
    :meth:`close` (or the end of a ``with`` block) abandons the request.
    """

    def __init__(
        self,
        client: "Client",
        inner: "iox2.PendingResponse",
        request_id: int,
        request_size: Tuple[int, int],
        timeout: Optional[float],
        sent_at: float,
    ) -> None:
        self._client = client
        self._inner: Optional["iox2.PendingResponse"] = inner
        self.request_id = request_id
        self._request_size = request_size
        self._sent_at = sent_at
        self._finished = False
        #: Seconds iteration waits for each answer; ``None`` = no limit.
        self.timeout = timeout

    @property
    def finished(self) -> bool:
        """The final answer (or a final refusal) has been returned."""
        return self._finished

    @property
    def is_connected(self) -> bool:
        """Whether the daemon still holds the request."""
        return self._inner is not None and bool(self._inner.is_connected)

    def _live(self) -> "iox2.PendingResponse":
        if self._inner is None:
            raise S2m2Error(f"request {self.request_id} was closed")
        return self._inner

    def try_next(self) -> Optional[Result]:
        """The next answer if it has arrived, else ``None``; raises for a
        refusal, and :class:`~s2m2.RequestFinished` after the final answer."""
        if self._finished:
            raise RequestFinished(f"request {self.request_id} has already had its final answer")
        inner = self._live()
        try:
            response = inner.receive()
        except _IOX2_ERRORS as e:
            if "ExceedsMaxBorrows" in str(e):
                raise S2m2Error(
                    f"request {self.request_id}: an answer of it is still held; release the "
                    "preview before receiving the next answer"
                ) from e
            raise IpcError("receiving the response", _detail(e)) from e
        if response is None:
            return None
        header = _copy_header(response)
        self._finished = header.status != Status.PREVIEW
        try:
            _check_answer(header, self._request_size)
            _check_planes(header, int(response.payload().len()))
            result = Result(response, header, time.monotonic() - self._sent_at)
        except BaseException:
            response.delete()
            raise
        return result

    def next(self, timeout: object = _PENDING_TIMEOUT) -> Result:
        """Waits up to ``timeout`` seconds (default: :attr:`timeout`; ``None``
        = no limit) for the next answer: the preview, then the final one."""
        timeout = self._timeout(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        client = self._client
        while True:
            result = self.try_next()
            if result is not None:
                return result
            if not self._live().is_connected:
                # A response sent just before letting go is still buffered.
                result = self.try_next()
                if result is not None:
                    return result
                client.cleanup_dead()
                self._finished = True
                raise Disconnected(
                    f"the daemon dropped request {self.request_id} without answering "
                    "(it stopped or crashed)"
                )
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                client.cleanup_dead()
                raise Timeout(f"no answer to request {self.request_id} within {timeout} s")
            sleep = _MAX_SLEEP if deadline is None else min(_MAX_SLEEP, deadline - now)
            client._wait_for_event(sleep)

    def _timeout(self, timeout: object) -> Optional[float]:
        if timeout is _PENDING_TIMEOUT:
            return self.timeout
        if timeout is None:
            return None
        if isinstance(timeout, (int, float)) and not isinstance(timeout, bool) and timeout >= 0:
            return float(timeout)
        raise InvalidOption(f"timeout {timeout!r}: seconds (>= 0) or None")

    def wait(self, timeout: object = _PENDING_TIMEOUT) -> Result:
        """The final answer, within ``timeout`` seconds in all (default:
        :attr:`timeout`); a preview on the way is released."""
        timeout = self._timeout(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            result = self.next(left)
            if not result.is_preview:
                return result
            result.release()

    def __iter__(self) -> Iterator[Result]:
        while not self._finished:
            yield self.next()

    def close(self) -> None:
        """Abandons the request (the daemon skips it if it has not started).
        Answers already returned stay valid. Idempotent."""
        inner, self._inner = self._inner, None
        if inner is not None:
            inner.delete()

    def __enter__(self) -> "Pending":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Request:
    """A request loaned in shared memory: write the images, then :meth:`submit`.

    ``left`` and ``right`` are writable uint8 arrays over the loaned payload
    (``height × width`` for ``GRAY8``, ``height × width × 3`` otherwise,
    rows ``row_stride`` bytes apart): fill them in place, e.g.
    ``camera.read(req.left)`` or ``req.left[:] = frame``. ``header`` is the
    request header in place and ``payload`` the whole payload as bytes, for
    producers with their own layout. None of them may be used after
    :meth:`submit`, :meth:`send` or :meth:`discard`.
    """

    def __init__(
        self,
        client: "Client",
        request: "iox2.RequestMut",
        payload_len: int,
        layout: Optional[RequestLayout],
        request_id: int,
    ) -> None:
        self._client = client
        self._loan = _Loan(request)
        self.request_id = request_id
        self.layout = layout
        self.header: RequestHeader = RequestHeader.from_address(int(request.user_header_ptr))
        buffer = _view(self._loan, int(request.payload_ptr), payload_len)
        self.payload: np.ndarray = np.frombuffer(buffer, dtype=np.uint8, count=payload_len)
        self.header.reset(request_id)
        self.left: Optional[np.ndarray] = None
        self.right: Optional[np.ndarray] = None
        if layout is None:
            self.payload[:] = 0
            return
        h = self.header
        h.width, h.height = layout.width, layout.height
        h.row_stride = layout.row_stride
        h.pixel_format = int(layout.pixel_format)
        h.left_offset, h.right_offset = layout.left_offset, layout.right_offset
        bpp = layout.pixel_format.bytes_per_pixel
        shape: Tuple[int, ...]
        if layout.pixel_format is PixelFormat.GRAY8:
            shape, strides = (layout.height, layout.width), (layout.row_stride, 1)
        else:
            shape, strides = (layout.height, layout.width, 3), (layout.row_stride, 3, 1)
        self.left = np.ndarray(shape, np.uint8, buffer, layout.left_offset, strides)
        self.right = np.ndarray(shape, np.uint8, buffer, layout.right_offset, strides)
        # What the images leave uncovered: row padding and the gap between them.
        image = layout.row_stride * layout.height
        packed = layout.width * bpp
        if layout.row_stride > packed:
            for offset in (layout.left_offset, layout.right_offset):
                rows = self.payload[offset : offset + image].reshape(layout.height, layout.row_stride)
                rows[:, packed:] = 0
        self.payload[layout.left_offset + image : layout.right_offset] = 0

    def _take(self) -> "iox2.RequestMut":
        request, self._loan.sample = self._loan.sample, None
        if request is None:
            raise S2m2Error(f"request {self.request_id} was already sent or discarded")
        return request  # type: ignore[return-value]

    def submit(self, *, timeout: Optional[float] = DEFAULT_TIMEOUT, **options: object) -> Pending:
        """Writes the options into the header and sends the request.

        Options (all keyword): ``outputs`` (:class:`Outputs`, int or
        ``"disparity,confidence"``; default all three), ``engine``
        (``"default"``, ``"s2m2"``, ``"classical"`` or :class:`Engine`),
        ``refinement_iterations`` (0..3, ``None`` = the daemon's default),
        ``allow_negative_disparity``, ``preview`` and ``preview_scale`` (2
        or 4), ``min_disparity`` / ``max_disparity`` (the classical
        engine's range; 0 = default maximum), ``deadline`` (seconds from
        now) or ``deadline_ns`` (absolute ``CLOCK_MONOTONIC``), ``fallback``,
        ``capture_timestamp_ns``, ``memory_budget`` (bytes, rounded up to
        MiB), ``tiling`` (0..64) and ``rig`` (the ``id`` of a ``[[rig]]`` of
        the daemon's configuration, 1..65535; ``None`` or 0 = none: the
        daemon rectifies a raw rig's pair, and ``Outputs.DEPTH`` needs a
        rig). ``timeout`` is how long iterating over
        the returned :class:`Pending` waits for each answer.
        """
        if self._loan.sample is None:
            raise S2m2Error(f"request {self.request_id} was already sent or discarded")
        unknown = sorted(set(options) - _OPTIONS)
        if unknown:
            raise InvalidOption(
                f"unknown option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}: "
                f"expected {', '.join(sorted(_OPTIONS))}"
            )
        try:
            _apply_options(self.header, **options)  # type: ignore[arg-type]
        except TypeError as e:
            raise InvalidOption(f"an option of the wrong type: {e}") from e
        return self.send(timeout=timeout)

    def send(self, *, timeout: Optional[float] = DEFAULT_TIMEOUT) -> Pending:
        """Sends the request with its header exactly as it is, then wakes
        the daemon."""
        header = self.header
        size = (header.width, header.height)
        request = self._take()
        self.left = self.right = None
        return self._client._send(request, self.request_id, size, timeout)

    def discard(self) -> None:
        """Gives the loan back without sending it. Idempotent."""
        self.left = self.right = None
        self._loan.release()

    def __enter__(self) -> "Request":
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()


# -- the client ---------------------------------------------------------------


class Client:
    """A connection to the depth service.

    ``service`` is the daemon's ``service_name`` and ``prefix`` its
    ``ipc_prefix``; ``name`` is the client port's name (default
    ``py<pid>-<n>``, unique on the host), which the daemon's status shows
    and which it uses to wake this client. Like iceoryx2's ports, a client
    belongs to the thread that uses it: open one per thread.
    """

    def __init__(
        self,
        service: str = DEFAULT_SERVICE_BASE,
        prefix: str = DEFAULT_IPC_PREFIX,
        name: Optional[str] = None,
        *,
        initial_request_bytes: int = DEFAULT_INITIAL_REQUEST_BYTES,
    ) -> None:
        self.service = service
        self.prefix = prefix
        self.name = _next_port_name() if name is None else name
        self._service_name = request_service_name(service)
        self._request_ids = itertools.count(1)
        self._closed = False
        self._node = None
        try:
            self._open(initial_request_bytes)
        except BaseException:
            self.close()
            raise

    def _open(self, initial_request_bytes: int) -> None:
        if initial_request_bytes < 1:
            raise InvalidOption(f"initial_request_bytes {initial_request_bytes} must be at least 1")
        step = "the iceoryx2 configuration"
        try:
            config = iox2.config.default()
            config.global_cfg.prefix = iox2.FileName.new(self.prefix)
            step = "creating the node"
            self._node = (
                iox2.NodeBuilder.new()
                .config(config)
                .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
                .create(iox2.ServiceType.Ipc)
            )
            step = "service name"
            names = [
                iox2.ServiceName.new(n)
                for n in (
                    self._service_name,
                    request_event_service_name(self.service),
                    response_event_service_name(self.service),
                )
            ]
            step = "port name"
            port_name = iox2.PortName.new(self.name)
            alignment = iox2.Alignment.new(PAYLOAD_ALIGNMENT)
        except _IOX2_ERRORS as e:
            raise IpcError(step, _detail(e)) from e

        try:
            self._service = (
                self._node.service_builder(names[0])
                .request_response(iox2.Slice[ctypes.c_uint8], iox2.Slice[ctypes.c_uint8])
                .request_header(RequestHeader)
                .response_header(ResponseHeader)
                .request_payload_alignment(alignment)
                .response_payload_alignment(alignment)
                .open()
            )
        except _IOX2_ERRORS as e:
            detail = _detail(e)
            if "DoesNotExist" in detail:
                raise NoDaemon(self._service_name, self.prefix) from e
            if "Incompatible" in detail:
                raise ProtocolMismatch(
                    f"the service {self._service_name!r} does not speak this client's protocol: "
                    f"{detail}"
                ) from e
            raise IpcError("opening the service", detail) from e
        if not self.daemon_present():
            raise NoDaemon(self._service_name, self.prefix)

        try:
            self._port = (
                self._service.client_builder()
                .name(port_name)
                .initial_max_slice_len(int(initial_request_bytes))
                .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
                .create()
            )
        except _IOX2_ERRORS as e:
            detail = _detail(e)
            if "ExceedsMaxSupportedClients" in detail:
                raise TooManyClients(
                    f"the daemon serving {self._service_name!r} admits no more clients"
                ) from e
            raise IpcError("creating the client port", detail) from e

        events = []
        for name in names[1:]:
            try:
                events.append(self._node.service_builder(name).event().open())
            except _IOX2_ERRORS as e:
                if "DoesNotExist" in _detail(e):
                    raise NoDaemon(self._service_name, self.prefix) from e
                raise IpcError(f"opening the event service {name}", _detail(e)) from e
        try:
            self._notifier = events[0].notifier_builder().create()
        except _IOX2_ERRORS as e:
            raise IpcError("creating the notifier", _detail(e)) from e
        try:
            self._listener = events[1].listener_builder().name(port_name).create()
        except _IOX2_ERRORS as e:
            raise IpcError("creating the listener", _detail(e)) from e

    # Connection.
    def daemon_present(self) -> bool:
        """Whether a daemon serves the service right now (as far as iceoryx2
        knows: a crashed one counts until it is cleaned up)."""
        return self._service.dynamic_config.number_of_servers > 0

    def cleanup_dead(self) -> None:
        """Removes what crashed processes (a daemon, say) left behind, so that
        a restarted daemon is reached. Waiting does this after a timeout."""
        if self._node is not None:
            try:
                self._node.try_cleanup_dead_nodes()
            except _IOX2_ERRORS:
                pass  # Best effort: the next request tries again.

    def _wait_for_event(self, seconds: float) -> None:
        try:
            self._listener.timed_wait(_duration(seconds))
        except _IOX2_ERRORS as e:
            raise IpcError("waiting for the response", _detail(e)) from e

    def close(self) -> None:
        """Closes the ports and the node. Results still held stay readable
        until released. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for attr in ("_listener", "_notifier", "_port"):
            port = self.__dict__.pop(attr, None)
            if port is not None:
                port.delete()
        self.__dict__.pop("_service", None)
        self._node = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<s2m2.Client {self.name} service {self.service!r} prefix {self.prefix!r}>"

    # Requests.
    def _check_open(self) -> None:
        if self._closed:
            raise S2m2Error("the client is closed")

    def _loan(self, payload_len: int, layout: Optional[RequestLayout]) -> Request:
        self._check_open()
        if payload_len < 1:
            raise InvalidOption(f"a payload of {payload_len} bytes")
        if not self.daemon_present():
            raise NoDaemon(self._service_name, self.prefix)
        try:
            uninit = self._port.loan_slice_uninit(payload_len)
        except _IOX2_ERRORS as e:
            detail = _detail(e)
            if "ExceedsMaxLoans" in detail or "ExceedsMaxActive" in detail:
                raise TooManyInFlight(
                    "too many requests in flight or loaned; finish or close one first"
                ) from e
            raise IpcError(f"loaning a request of {payload_len} bytes", detail) from e
        return Request(self, uninit.assume_init(), payload_len, layout, next(self._request_ids))

    def loan(
        self,
        width: int,
        height: int,
        pixel_format: Union[PixelFormat, int] = PixelFormat.RGB8,
        *,
        row_stride: Optional[int] = None,
    ) -> Request:
        """Loans a request for two ``width × height`` images: the left at
        offset 0, the right at the next 64-byte boundary, rows ``row_stride``
        bytes apart (default packed). Fill ``left`` and ``right``, then
        :meth:`Request.submit`."""
        try:
            layout = request_layout(int(width), int(height), PixelFormat(pixel_format), row_stride)
        except ValueError as e:
            raise InvalidOption(str(e)) from e
        return self._loan(layout.payload_len, layout)

    def loan_custom(self, payload_len: int) -> Request:
        """Loans a zeroed request of ``payload_len`` bytes with a default
        header and no geometry: set ``header`` and ``payload`` yourself,
        then :meth:`Request.send` (or :meth:`Request.submit`). Everything in
        it is checked by the daemon."""
        return self._loan(int(payload_len), None)

    def _send(
        self,
        request: "iox2.RequestMut",
        request_id: int,
        size: Tuple[int, int],
        timeout: Optional[float],
    ) -> Pending:
        self._check_open()
        sent_at = time.monotonic()
        try:
            inner = request.send()
        except _IOX2_ERRORS as e:
            detail = _detail(e)
            if "ExceedsMaxActiveRequests" in detail:
                raise TooManyInFlight(
                    "too many requests in flight; wait for one (or close it) first"
                ) from e
            raise IpcError("sending the request", detail) from e
        try:
            self._notifier.notify()
        except _IOX2_ERRORS:
            # The daemon still finds the request at its next housekeeping tick.
            pass
        return Pending(self, inner, request_id, size, timeout, sent_at)

    def submit(
        self,
        left: np.ndarray,
        right: np.ndarray,
        *,
        pixel_format: Optional[Union[PixelFormat, int]] = None,
        timeout: Optional[float] = DEFAULT_TIMEOUT,
        **options: object,
    ) -> Pending:
        """Copies two images into a new request and submits it.

        ``left`` and ``right`` are uint8 arrays of one shape: ``H × W`` (gray)
        or ``H × W × 3`` (RGB; pass ``pixel_format=PixelFormat.BGR8`` for
        OpenCV's channel order). The options are :meth:`Request.submit`'s."""
        fmt, (height, width) = _image_format(left, right, pixel_format)
        req = self.loan(width, height, fmt)
        try:
            assert req.left is not None and req.right is not None
            req.left[...] = left
            req.right[...] = right
            return req.submit(timeout=timeout, **options)
        except BaseException:
            req.discard()
            raise

    def infer(
        self,
        left: np.ndarray,
        right: np.ndarray,
        *,
        pixel_format: Optional[Union[PixelFormat, int]] = None,
        timeout: Optional[float] = DEFAULT_TIMEOUT,
        **options: object,
    ) -> Result:
        """Submits a pair and waits up to ``timeout`` seconds for the final
        answer (a preview, if asked for, is released on the way). The
        returned :class:`Result`'s planes are views into shared memory,
        valid until it is released."""
        with self.submit(left, right, pixel_format=pixel_format, timeout=timeout, **options) as p:
            return p.wait()


def _image_format(
    left: np.ndarray, right: np.ndarray, pixel_format: Optional[Union[PixelFormat, int]]
) -> Tuple[PixelFormat, Tuple[int, int]]:
    for which, img in (("left", left), ("right", right)):
        if not isinstance(img, np.ndarray):
            raise InvalidOption(f"the {which} image is a {type(img).__name__}, not a numpy array")
        if img.dtype != np.uint8:
            raise InvalidOption(f"the {which} image has dtype {img.dtype}; uint8 is needed")
    if left.shape != right.shape:
        raise InvalidOption(f"the images differ in shape: {left.shape} and {right.shape}")
    if left.ndim == 2:
        natural = PixelFormat.GRAY8
    elif left.ndim == 3 and left.shape[2] == 3:
        natural = PixelFormat.RGB8
    else:
        raise InvalidOption(f"images of shape {left.shape}: H×W (gray) or H×W×3 (colour) needed")
    if pixel_format is None:
        fmt = natural
    else:
        try:
            fmt = PixelFormat(pixel_format)
        except ValueError:
            raise InvalidOption(f"unknown pixel format {pixel_format!r}") from None
        if (fmt is PixelFormat.GRAY8) != (natural is PixelFormat.GRAY8):
            raise InvalidOption(f"images of shape {left.shape} are not {fmt.wire_name}")
    return fmt, (int(left.shape[0]), int(left.shape[1]))
