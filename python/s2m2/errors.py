"""The exceptions of the client: one base, ``S2m2Error``, and a class per cause."""

from __future__ import annotations

from typing import Optional, Union

from .wire import Reason, Status


class S2m2Error(Exception):
    """Base of every error this package raises."""


class IpcError(S2m2Error):
    """An iceoryx2 call failed. ``what`` says which step, ``detail`` what
    iceoryx2 reported; the original exception is the ``__cause__``."""

    def __init__(self, what: str, detail: str) -> None:
        super().__init__(f"iceoryx2: {what}: {detail}")
        self.what = what
        self.detail = detail


class NoDaemon(S2m2Error):
    """No daemon serves the service under this iceoryx2 prefix."""

    def __init__(self, service: str, prefix: str) -> None:
        super().__init__(
            f"no s2m2 daemon serves {service!r} (iceoryx2 prefix {prefix!r}); start s2m2d first"
        )
        self.service = service
        self.prefix = prefix


class ProtocolMismatch(S2m2Error):
    """The service exists with other header types or settings than this client's."""


class TooManyClients(S2m2Error):
    """The daemon admits no more clients (its ``max_clients``)."""


class TooManyInFlight(S2m2Error):
    """This client already has as many requests outstanding as the daemon
    allows (``in_flight_per_client``): finish or drop one first."""


class InvalidOption(S2m2Error, ValueError):
    """An argument cannot be put on the wire (out of range, wrong type or shape)."""


class Timeout(S2m2Error, TimeoutError):
    """No answer within the timeout (the daemon may be busy, or gone)."""


class Disconnected(S2m2Error):
    """The daemon let go of the request without answering (it stopped or crashed)."""


class MalformedResponse(S2m2Error):
    """The response does not follow the protocol (magic, version, size, layout)."""


class RequestFinished(S2m2Error):
    """The request's final answer was already returned; nothing more comes."""


class Rejected(S2m2Error):
    """The daemon answered the request without planes. ``status`` is the
    ``Status``, ``reason`` the ``Reason`` (``None`` but for
    ``INVALID_REQUEST``; an ``int`` for a code this package does not know),
    ``header`` a copy of the response header."""

    def __init__(
        self,
        request_id: int,
        status: Status,
        reason: Optional[Union[Reason, int]] = None,
        header: object = None,
        message: Optional[str] = None,
    ) -> None:
        if message is None:
            message = f"request {request_id} was answered {status.wire_name}"
            if reason is not None:
                message += f" ({_reason_text(reason)})"
        super().__init__(message)
        self.request_id = request_id
        self.status = status
        self.reason = reason
        self.header = header

    @property
    def reason_name(self) -> Optional[str]:
        """The reason's wire name (``"unknown-pixel-format"``), or ``None``."""
        if self.reason is None:
            return None
        return _reason_text(self.reason)

    @property
    def reason_code(self) -> Optional[int]:
        """The reason's number on the wire, or ``None``."""
        return None if self.reason is None else int(self.reason)


def _reason_text(reason: Union[Reason, int]) -> str:
    return reason.wire_name if isinstance(reason, Reason) else f"reason code {int(reason)}"


class InvalidRequest(Rejected):
    """The request failed the daemon's checks: see ``reason``."""


class BudgetTooSmall(InvalidRequest):
    """No plan fits the memory budget; ``minimum_bytes`` is the least budget
    this frame needs."""

    def __init__(self, request_id: int, minimum_bytes: int, header: object = None) -> None:
        super().__init__(
            request_id,
            Status.INVALID_REQUEST,
            Reason.BUDGET_TOO_SMALL,
            header,
            message=(
                f"request {request_id}: the memory budget is too small; this frame "
                f"needs at least {minimum_bytes} bytes"
            ),
        )
        self.minimum_bytes = minimum_bytes


class Overloaded(Rejected):
    """The daemon's queue or client limit was full."""


class Expired(Rejected):
    """The deadline passed (or could not be met) before work started."""


class EngineError(Rejected):
    """The computation failed in the daemon."""


class ShuttingDown(Rejected):
    """The daemon is stopping."""


class Dropped(Rejected):
    """Replaced by a newer request of this client (queue policy ``latest``)."""


#: The exception class for each final status without planes.
REJECTIONS = {
    Status.INVALID_REQUEST: InvalidRequest,
    Status.OVERLOADED: Overloaded,
    Status.EXPIRED: Expired,
    Status.ENGINE_ERROR: EngineError,
    Status.SHUTTING_DOWN: ShuttingDown,
    Status.DROPPED: Dropped,
}
