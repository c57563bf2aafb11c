"""One clock abstraction for the loop: "now" and "sleep until", real or virtual.

:class:`RealClock` uses ``time.monotonic_ns`` and one of two wake strategies
(LIBRARY-NOTES, measured on this kind of machine, 5 ms loop):

- ``"sleep"``: ``time.sleep`` to the absolute deadline; lateness p50 ~70-115 us.
- ``"sleep-spin"``: sleep until ``spin_s`` before the deadline, then spin on the clock;
  lateness p50 ~0.1 us, p99 ~5 us for ~4 % of a core at 200 Hz (the default).

:class:`VirtualClock` jumps to the deadline at once, so the same loop runs as fast as the
CPU allows; the simulated rig reads the same clock and advances exactly one period per
cycle.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable

WAKE_CHOICES = ("sleep", "sleep-spin")


class Clock(ABC):
    """Monotonic nanoseconds and an absolute-deadline sleep."""

    #: True for a virtual clock (no wall-clock deadlines are meaningful).
    virtual = False

    @abstractmethod
    def now_ns(self) -> int:
        """Current time, ns."""

    @abstractmethod
    def sleep_until(self, deadline_ns: int, warm: Callable[[], None] | None = None) -> None:
        """Return at (or as soon as possible after) ``deadline_ns``.

        ``warm``: called once just before the deadline, where the strategy busy-waits
        anyway (``sleep-spin``: when the sleep ends), to bring the next cycle's code and
        data back into the caches; other strategies and virtual clocks ignore it.
        """


class RealClock(Clock):
    """``time.monotonic_ns`` with the ``"sleep"`` or ``"sleep-spin"`` wake strategy."""

    def __init__(self, wake: str = "sleep-spin", spin_s: float = 0.0002) -> None:
        if wake not in WAKE_CHOICES:
            raise ValueError(f"wake={wake!r}: expected one of {WAKE_CHOICES}")
        self.wake = wake
        self.spin_ns = int(spin_s * 1e9) if wake == "sleep-spin" else 0

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int, warm: Callable[[], None] | None = None) -> None:
        remaining = deadline_ns - time.monotonic_ns() - self.spin_ns
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        if self.spin_ns:
            if warm is not None and remaining > 0:  # not when already late
                warm()
            while time.monotonic_ns() < deadline_ns:
                pass


class VirtualClock(Clock):
    """A clock that only moves when slept on: ``sleep_until`` jumps to the deadline."""

    virtual = True

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = start_ns

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, deadline_ns: int, warm: Callable[[], None] | None = None) -> None:
        if deadline_ns > self._now_ns:
            self._now_ns = deadline_ns

    def advance(self, dt_ns: int) -> None:
        """Move time forward by ``dt_ns`` (tests: simulate a slow cycle)."""
        self._now_ns += dt_ns
