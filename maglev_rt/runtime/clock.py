"""One clock abstraction for the loop: "now" and "sleep until", real, rig-paced or virtual.

:class:`RealClock` uses ``time.monotonic_ns`` and one of two wake strategies:

- ``"sleep"``: sleep to the absolute deadline.
- ``"sleep-spin"``: sleep until ``spin_s`` before the deadline, then spin on the clock (the
  default): a wake that is late by the spin's resolution instead of the sleep's, for the
  CPU time of the spin.

Either sleeps in slices of at most ``sleep_slice_s`` (0: one sleep). A CPU that idles
longer than a fraction of a millisecond may come back slow (a virtual machine's host
deschedules an idle vCPU, bare metal enters a deep idle state), which makes the next
cycle late and long; short slices keep it awake. The slices are slept by the compiled
:mod:`maglev_rt.runtime._wait` (absolute ``clock_nanosleep`` slices with the GIL released
once for the whole wait: a loop of ``time.sleep`` calls would take the GIL back after
every slice, and on a loaded machine each of those may wait for a preempted thread that
holds it). The extension is required: importing this module without it (or with a stale
build) raises :class:`ImportError` saying how to rebuild. ``BENCHMARKS.md`` has the
measurements.

:class:`RigClock` (``loop.clock_source = "rig"``) makes the rig's sample clock the
master: it sleeps on the host clock until ``lead_s`` before the period's sample is due,
then blocks on the device until that sample arrives (at most ``grace_s`` past the due
time; in slices of ``sleep_slice_s`` like the sleep), so the cycle starts on the arrival and
the read never waits. The due time of
sample ``seq`` is ``base + seq * period``, ``base`` the earliest ``arrival - seq * period``
seen (a late delivery, which a busy machine inflicts on a pty's bytes, or a sample that
was already waiting, never moves it later), leaking 1 us per period toward later arrivals
so that a rig clock slower than the host's (100 ppm: 0.5 us per period) is followed too; a
faster one gives new minima at once. Three samples in a row more than half a period later
than due (a rig restart, a long stall) re-lock ``base`` on the arrival.

:class:`VirtualClock` jumps to the deadline at once, so the same loop runs as fast as the
CPU allows; the simulated rig reads the same clock and advances exactly one period per
cycle.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Protocol

WAKE_CHOICES = ("sleep", "sleep-spin")
#: The extension's ABI this module speaks (``_wait.c``'s ``ABI``).
WAIT_ABI = 2

try:
    from maglev_rt.runtime import _wait  # type: ignore[attr-defined]
except ImportError as e:
    raise ImportError(f"maglev_rt.runtime._wait, the loop's compiled wait, is not built ({e}):"
                      " install a C compiler (apt-get install gcc), then rebuild with"
                      " pip install -e .") from e
if getattr(_wait, "ABI", None) != WAIT_ABI:
    raise ImportError(f"maglev_rt.runtime._wait is stale (ABI {getattr(_wait, 'ABI', None)},"
                      f" this code speaks {WAIT_ABI}): rebuild it with pip install -e .")

#: ``wait_until(wake_ns, slice_ns)``: sleep on ``CLOCK_MONOTONIC`` until ``wake_ns`` in
#: slices of at most ``slice_ns`` (0: one sleep), the GIL released for the whole wait.
wait_until: Callable[[int, int], None] = _wait.sleep_until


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

    def aligned(self, deadline_ns: int) -> int:
        """The deadline of the cycle that :meth:`sleep_until` just started (host clocks:
        ``deadline_ns`` itself; :class:`RigClock`: the sample's arrival)."""
        return deadline_ns


class RealClock(Clock):
    """``time.monotonic_ns`` with the ``"sleep"`` or ``"sleep-spin"`` wake strategy.

    Parameters
    ----------
    wake : ``"sleep"`` or ``"sleep-spin"`` (module docstring).
    spin_s : with ``"sleep-spin"``, how long before the deadline the sleep ends and the
        spin starts, s.
    sleep_slice_s : longest single sleep, s; a longer wait is slept in slices of this
        length and one shorter remainder (0: one sleep), >= 0.
    """

    def __init__(self, wake: str = "sleep-spin", spin_s: float = 0.0002,
                 sleep_slice_s: float = 0.0) -> None:
        if wake not in WAKE_CHOICES:
            raise ValueError(f"wake={wake!r}: expected one of {WAKE_CHOICES}")
        if not sleep_slice_s >= 0.0:
            raise ValueError(f"sleep_slice_s={sleep_slice_s!r}: must be >= 0")
        self.wake = wake
        self.spin_ns = int(spin_s * 1e9) if wake == "sleep-spin" else 0
        #: The longest single sleep, ns (0: one sleep per wait).
        self.slice_ns = round(sleep_slice_s * 1e9)
        self._sleep_until = wait_until
        #: Who sleeps the slices (the run summary's ``wait_kernel``): the compiled wait.
        self.wait_kernel_name = "c"
        #: When the last wait's sleep returned (before any spin; "now" when it was late
        #: already), ns: its lateness against ``deadline - spin_s`` is the wake-up that
        #: ``cyclictest`` measures (``tools.bench_loop``).
        self.woke_ns = 0

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int, warm: Callable[[], None] | None = None) -> None:
        wake_ns = deadline_ns - self.spin_ns
        on_time = wake_ns > time.monotonic_ns()
        if on_time:  # in slices: no idle period longer than one
            self._sleep_until(wake_ns, self.slice_ns)
        self.woke_ns = time.monotonic_ns()
        if self.spin_ns:
            if warm is not None and on_time:  # not when already late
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


class SampleSource(Protocol):
    """A device that can wait for its next sample (:class:`hal.rig_link.RigLink`)."""

    def wait_sample(self, deadline_ns: int) -> bool: ...
    @property
    def sample_arrival_ns(self) -> int: ...
    @property
    def sample_seq(self) -> int: ...


class RigClock(Clock):
    """The rig's sample clock as the master: each cycle starts when its sample arrives.

    Parameters
    ----------
    device : the open device (``wait_sample``, ``sample_arrival_ns``, ``sample_seq``; the
        arrival on the same monotonic clock as ``base``).
    base : the host clock it sleeps on until ``lead_s`` before a sample is due; the wait
        on the device that follows is cut in ``base.slice_ns`` slices as well (each a
        :meth:`~hal.rig_link.RigLink.wait_sample` call that returns at the arrival).
    lead_s : how early it starts waiting on the device (absorbs arrival jitter), s.
    grace_s : how long past the due time a missing sample is waited for, s; then the
        cycle runs on the nominal deadline (the read reports a stale sample).
    period_s : the rig's sample period, s.
    leak_s : how much later per period the due time may drift (rig clock slower than the
        host's), s.
    """

    def __init__(self, device: SampleSource, base: RealClock, lead_s: float,
                 grace_s: float, period_s: float = 0.005, leak_s: float = 1e-6) -> None:
        if not (lead_s >= 0.0 and grace_s >= 0.0 and period_s > 0.0 and leak_s >= 0.0):
            raise ValueError(f"lead_s={lead_s}, grace_s={grace_s}, leak_s={leak_s} must be "
                             f">= 0 and period_s={period_s} > 0")
        self.device = device
        self.base = base
        self.lead_ns = round(lead_s * 1e9)
        self.grace_ns = round(grace_s * 1e9)
        self.period_ns = round(period_s * 1e9)
        self.leak_ns = round(leak_s * 1e9)
        self._arrived = False
        self._offset_ns: int | None = None  # earliest arrival - seq * period seen
        self._late_run = 0
        #: Cycles started by a sample's arrival, by the grace running out, and re-locks.
        self.synced = 0
        self.missed = 0
        self.relocks = 0

    def now_ns(self) -> int:
        return self.base.now_ns()

    def sleep_until(self, deadline_ns: int, warm: Callable[[], None] | None = None) -> None:
        self.base.sleep_until(deadline_ns - self.lead_ns, warm)
        try:
            self._arrived = self._wait_sample(deadline_ns + self.grace_ns)
        except Exception:  # the read that follows reports the device's error
            self._arrived = False
        if self._arrived:
            self.synced += 1
        else:
            self.missed += 1

    def _wait_sample(self, until_ns: int) -> bool:
        """The device's wait for the next sample until ``until_ns``, in slices of at most
        the base clock's ``slice_ns`` (none when it is 0)."""
        device = self.device
        step_ns = self.base.slice_ns
        if step_ns:
            now = self.base.now_ns
            while (t_ns := now() + step_ns) < until_ns:
                if device.wait_sample(t_ns):
                    return True
        return device.wait_sample(until_ns)

    def aligned(self, deadline_ns: int) -> int:
        """The due time of the sample that started this cycle (its lateness is the
        cycle's ``lateness_us``); the nominal deadline when none came."""
        if not self._arrived:
            return deadline_ns
        seq_ns = self.device.sample_seq * self.period_ns
        x = self.device.sample_arrival_ns - seq_ns
        off = self._offset_ns
        if off is None or x <= off:
            self._late_run = 0
            if off is None:
                self.relocks += 1
            off = x
        elif x - off > self.period_ns // 2:
            self._late_run += 1
            if self._late_run >= 3:
                self._late_run = 0
                self.relocks += 1
                off = x
        else:
            self._late_run = 0
            off += self.leak_ns
        self._offset_ns = off
        return off + seq_ns
