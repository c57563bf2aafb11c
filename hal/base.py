"""The hardware-abstraction contract every backend implements.

One small interface (:class:`Device`), one mutable :class:`Sample` that the caller
preallocates and the backend fills in place (so a read allocates nothing), status codes
as plain ints, and one tree of errors rooted in :class:`HalError` whose members also
subclass the matching stdlib type (the python-can habit:
``class CanTimeoutError(CanError, TimeoutError)``).

Life cycle (ros2_control's split): ``open()`` and ``close()`` run outside real time and
may raise; ``read()`` and ``write()`` run inside the loop. ``read()`` reports the normal
events (no new sample yet, a frame dropped) through ``Sample.status`` and raises only
on a device failure (:class:`HalReadError`); ``write()`` raises :class:`HalWriteError`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

# Sample.status values (ints, so that a read allocates nothing).
#: A new sample from the sensor.
STATUS_OK = 0
#: No new sample since the last read; ``y_v``/``t_ns``/``seq`` hold the last one.
STATUS_STALE = 1
#: The device answered but the sample is unusable (bad frame, ADC error, rig fault).
STATUS_INVALID = 2

STATUS_NAMES = {STATUS_OK: "ok", STATUS_STALE: "stale", STATUS_INVALID: "invalid"}

#: A clock giving monotonic nanoseconds (``time.monotonic_ns`` or a virtual clock).
NowNs = Callable[[], int]


class Sample:
    """One sensor reading, preallocated by the caller and filled by :meth:`Device.read`.

    Attributes
    ----------
    y_v : sensor voltage in V (NaN until the first sample).
    t_ns : time of the sample in ns on the device's clock.
    seq : sequence number of the sample (the rig's own where it has one).
    status : one of ``STATUS_OK``, ``STATUS_STALE``, ``STATUS_INVALID``.
    """

    __slots__ = ("seq", "status", "t_ns", "y_v")

    def __init__(self) -> None:
        self.y_v = float("nan")
        self.t_ns = 0
        self.seq = -1
        self.status = STATUS_STALE

    def __repr__(self) -> str:
        return (
            f"Sample(y_v={self.y_v!r}, t_ns={self.t_ns}, seq={self.seq}, "
            f"status={STATUS_NAMES.get(self.status, self.status)})"
        )


class HalError(Exception):
    """Root of every error raised by a HAL backend."""


class HalDependencyError(HalError, ImportError):
    """A backend's optional library or driver is missing; the message says what to install."""


class HalOpenError(HalError, OSError):
    """The device could not be opened or configured."""


class HalReadError(HalError, OSError):
    """Reading from an open device failed (not a mere stale sample)."""


class HalWriteError(HalError, OSError):
    """Writing the coil voltage failed."""


class HalTimeoutError(HalError, TimeoutError):
    """The device did not answer within its timeout."""


class Device(ABC):
    """A rig: a sensor voltage in, a coil-driver voltage out."""

    #: Registry name of the backend (``"sim"``, ``"serial"``, ...).
    name: str = "device"

    @abstractmethod
    def open(self) -> None:
        """Open and configure the device. Raises :class:`HalOpenError` (or a subclass)."""

    @abstractmethod
    def read(self, out: Sample) -> None:
        """Fill ``out`` in place with the newest sample (no allocation, no blocking
        beyond the backend's configured read timeout)."""

    @abstractmethod
    def write(self, u_v: float) -> None:
        """Command the coil-driver voltage ``u_v`` (V). The caller has already limited it."""

    @abstractmethod
    def close(self) -> None:
        """Release the device. Safe to call twice and after a failed ``open``."""

    def counters(self) -> dict[str, int]:
        """Backend counters (frames received, dropped by reason, ...), read off the loop."""
        return {}

    def __enter__(self) -> Device:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
