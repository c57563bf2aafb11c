"""One clock abstraction for the loop: "now" and "sleep until", real, rig-paced or virtual.

:class:`RealClock` uses ``time.monotonic_ns`` and one of two wake strategies (measured on
this kind of machine, 5 ms loop):

- ``"sleep"``: sleep to the absolute deadline; lateness p50 6.4 us, p99 30.7 us at 200 Hz
  in the latest ``BENCHMARKS.md`` run (with the slices below; about 70-115 us at p50 in
  one sleep, LIBRARY-NOTES).
- ``"sleep-spin"``: sleep until ``spin_s`` before the deadline, then spin on the clock;
  lateness p50 0.5 us, p99 2.3 us at 200 Hz in that run, for 9-10 % of a core (the
  default).

Either sleeps in slices of at most ``sleep_slice_s`` (``loop.sleep_slice_s``, default
0.1 ms; 0: one sleep). On this 2-core KVM guest a thread that idles longer than about 0.2 ms
comes back to a slow CPU for milliseconds, spin or not: the same cycle then takes 2-3x as
long and the wake is late by up to 0.2 ms (likely the host: KVM polls a halted vCPU for up
to its halt-polling window, 0.2 ms by default, then deschedules it and lets the core idle
deeply). Idle periods of 0.1 ms or less keep it fast (0.3 ms ones do not). The slices are
slept by the compiled :mod:`maglev_rt.runtime._wait` (absolute ``clock_nanosleep`` slices,
the GIL released once per wait), or where it is not built by :func:`py_sleep_until`
(``time.sleep`` per slice, the GIL taken back after each). Measured with
``tools.bench_loop.loop_run``, 8 s per arm, alternating, idle machine: at 1 kHz the compute
p50 went from 82-83 us (one sleep) to 26-27 us (compiled slices; 27-28 with Python ones),
the p99 from 119-124 to 66-69 us (83-104), the wake lateness p99 from 82-157 to 1.6-1.9 us,
for the same 25-26 % of a core; at 200 Hz the compute p50 from 76-95 to 24-39 us and the
lateness p99 from 60-260 to 2-3 us, for 9-10 % of a core instead of 6 %. Under two busy
loops on the 2 cores the vCPUs never idle and the slices gain nothing: at 200 Hz no cycle
was late past the next period either way; at 1 kHz 0-6 of 8,100 cycles per 8 s were (four
runs, compiled slices; 6-9 with Python ones), against 0-2 with one sleep (eight runs), none
faulted. ``BENCHMARKS.md`` has the old wait side by side (``sleep-spin-one-sleep``). On bare
metal the slices keep the CPU out of its deep idle states in the same way (not measured
here).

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
#: Who sleeps the slices: ``"c"`` (:mod:`maglev_rt.runtime._wait`, the GIL released once
#: per wait), ``"python"`` (``time.sleep`` per slice), ``"auto"`` (C when it is built).
WAIT_KERNELS = ("auto", "c", "python")
#: The extension's ABI this module speaks (``_wait.c``'s ``ABI``).
WAIT_ABI = 1


def py_sleep_until(wake_ns: int, slice_ns: int) -> None:
    """Sleep until ``wake_ns`` (``time.monotonic_ns``) in slices of at most ``slice_ns``
    (0: one sleep): the reference of the compiled ``_wait.sleep_until``, which does the
    same with the GIL released once for the whole wait (this takes it back per slice)."""
    remaining = wake_ns - time.monotonic_ns()
    if slice_ns:
        while remaining > slice_ns:
            time.sleep(slice_ns * 1e-9)
            remaining = wake_ns - time.monotonic_ns()
    if remaining > 0:
        time.sleep(remaining * 1e-9)


def _load_c_wait() -> tuple[Callable[[int, int], None] | None, str]:
    try:
        from maglev_rt.runtime import _wait  # type: ignore[attr-defined]
    except ImportError as e:
        return None, (f"the compiled wait is not built ({e}); install with a C compiler "
                      "(apt-get install gcc), then pip install -e . again")
    if getattr(_wait, "ABI", None) != WAIT_ABI:
        return None, "the compiled wait is stale; rebuild it with pip install -e ."
    fn: Callable[[int, int], None] = _wait.sleep_until
    return fn, ""


c_sleep_until, C_WAIT_MISSING = _load_c_wait()
#: True when the compiled wait is importable and current.
C_WAIT_AVAILABLE = c_sleep_until is not None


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
    wait_kernel : who sleeps them (:data:`WAIT_KERNELS`; ``"auto"``: the compiled wait
        when it is built, else :func:`py_sleep_until`). ``wait_kernel_name`` says which.
    """

    def __init__(self, wake: str = "sleep-spin", spin_s: float = 0.0002,
                 sleep_slice_s: float = 0.0, wait_kernel: str = "auto") -> None:
        if wake not in WAKE_CHOICES:
            raise ValueError(f"wake={wake!r}: expected one of {WAKE_CHOICES}")
        if not sleep_slice_s >= 0.0:
            raise ValueError(f"sleep_slice_s={sleep_slice_s!r}: must be >= 0")
        if wait_kernel not in WAIT_KERNELS:
            raise ValueError(f"wait_kernel={wait_kernel!r}: expected one of {WAIT_KERNELS}")
        if wait_kernel == "c" and c_sleep_until is None:
            raise ValueError(f"wait_kernel='c': {C_WAIT_MISSING}")
        self.wake = wake
        self.spin_ns = int(spin_s * 1e9) if wake == "sleep-spin" else 0
        #: The longest single sleep, ns (0: one sleep per wait).
        self.slice_ns = round(sleep_slice_s * 1e9)
        sleep: Callable[[int, int], None] = py_sleep_until
        if wait_kernel != "python" and c_sleep_until is not None:
            sleep = c_sleep_until
        self._sleep_until = sleep
        self.wait_kernel_name = "python" if sleep is py_sleep_until else "c"

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int, warm: Callable[[], None] | None = None) -> None:
        wake_ns = deadline_ns - self.spin_ns
        on_time = wake_ns > time.monotonic_ns()
        if on_time:  # in slices: no idle period longer than one
            self._sleep_until(wake_ns, self.slice_ns)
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
