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

# Sample.rig_flags bits (the rig's own report; the same bits as hal.protocol's FLAG_*).
#: The rig applies the host's commands.
RIG_ARMED = 0x01
#: The rig's watchdog tripped and is latched: the coil is held at its safe value.
RIG_WATCHDOG = 0x02
#: The rig flags its sensor reading unusable.
RIG_SENSOR_FAULT = 0x04

#: A clock giving monotonic nanoseconds (``time.monotonic_ns`` or a virtual clock).
NowNs = Callable[[], int]


class Sample:
    """One sensor reading, preallocated by the caller and filled by :meth:`Device.read`.

    Attributes
    ----------
    y_v : sensor voltage in V (NaN until the first sample).
    t_ns : when the sensor was sampled, in ns on the reader's clock (``now_ns``): the
        read time for a local device, the rig's sampling time mapped to the host's clock
        for a rig link (:class:`hal.rig_link.RigLink`), so ``now - t_ns`` is the age.
    rx_ns : when the reader received the sample, in ns on the same clock: the read time
        for a local device, the decode time for a rig link (there ``t_ns`` is earlier, an
        upper bound of the age). The loop's ``sample_to_command_us`` starts here.
    seq : sequence number of the sample (the rig's own where it has one).
    status : one of ``STATUS_OK``, ``STATUS_STALE``, ``STATUS_INVALID``.
    u_applied_v : the coil voltage the rig reports applying (V); NaN when the device
        does not report it.
    rig_flags : the rig's own state (``RIG_ARMED | RIG_WATCHDOG | RIG_SENSOR_FAULT``);
        -1 when the device does not report it.
    """

    __slots__ = ("rig_flags", "rx_ns", "seq", "status", "t_ns", "u_applied_v", "y_v")

    def __init__(self) -> None:
        self.y_v = float("nan")
        self.t_ns = 0
        self.rx_ns = 0
        self.seq = -1
        self.status = STATUS_STALE
        self.u_applied_v = float("nan")
        self.rig_flags = -1

    def __repr__(self) -> str:
        return (f"Sample(y_v={self.y_v!r}, t_ns={self.t_ns}, seq={self.seq}, "
                f"status={STATUS_NAMES.get(self.status, self.status)})")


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


class HalRigFaultError(HalReadError):
    """The rig link shows a fault that ends the run at once (the rig restarted, its clock
    stepped, the link is lost); the message is the reason."""


class HalLinkLostError(HalRigFaultError, HalWriteError):
    """The link to the rig is gone (the port hung up, the bus failed): nothing written
    reaches the rig; :attr:`holder` says what holds the coil instead."""

    holder = "the rig's own watchdog, not the daemon, drives it to the safe value"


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

    def idle(self) -> None:  # noqa: B027 (a no-op by design for most backends)
        """Do now what the next :meth:`read` would otherwise do on the cycle (the loop
        calls it while it busy-waits for the next deadline, on the real clock); nothing by
        default. Must not block, and leave the device's behaviour unchanged."""

    def counters(self) -> dict[str, int]:
        """Backend counters (frames received, dropped by reason, ...), read off the loop."""
        return {}

    def __enter__(self) -> Device:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
