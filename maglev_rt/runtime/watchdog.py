"""The watchdog: a thread that ends a run whose cycle is stuck.

A cycle still running (``busy``, ``cycles`` unchanged) at five wakes in a row, a fifth of
:data:`STUCK_PERIODS` periods (at least :data:`STUCK_MIN_S`) apart, is stuck: the watchdog
records the fault, parks the loop's device, ramps the coil to ``safe_u_v`` at the slew limit
(not on the simulated rig) and calls ``on_stuck`` (exit 4). Bounds and what is safe per
backend: docs/faults.md, "A stuck cycle, and how long a stop takes".
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import threading
import time
from collections.abc import Callable

from hal.base import Device, HalError, Sample
from maglev_rt.runtime.loop import ControlLoop
from maglev_rt.runtime.supervisor import RAMP_DOWN

#: A cycle running this many periods, and at least :data:`STUCK_MIN_S`, is stuck.
STUCK_PERIODS = 50
STUCK_MIN_S = 0.25


class _Parked(Device):
    """A tripped loop's device: nothing reaches the rig; a call waits for the exit."""

    name = "parked"

    def open(self) -> None:
        pass

    close = open

    def read(self, out: Sample) -> None:
        self.write(0.0)

    def write(self, u_v: float) -> None:
        threading.Event().wait()


class Watchdog:
    """Watch ``loop`` from a daemon thread (:meth:`start` .. :meth:`stop`).

    Parameters
    ----------
    loop : the control loop (``busy``, ``cycles``, ``device``, ``limiter``, ``supervisor``).
    safe_u_v : the coil's safe value, V.
    on_stuck : called on the watchdog thread with the reason once the coil is safe; must
        end the process (the control thread never returns from the stuck call).
    """

    def __init__(self, loop: ControlLoop, safe_u_v: float,
                 on_stuck: Callable[[str], None]) -> None:
        self.loop = loop
        self.safe_u_v = safe_u_v
        self.on_stuck = on_stuck
        self.stuck_s = max(STUCK_PERIODS * loop.period_s, STUCK_MIN_S)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="maglev-watchdog", daemon=True)

    def start(self) -> Watchdog:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        with contextlib.suppress(OSError):  # under SCHED_FIFO: above the control thread
            if os.sched_getscheduler(0) == os.SCHED_FIFO:
                prio = os.sched_getparam(0).sched_priority + 1
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        loop, seen, since, wakes = self.loop, -1, 0.0, 0
        while not self._stop.wait(self.stuck_s / 5):
            now = time.monotonic()
            busy, cycles = loop.busy, loop.cycles
            if not busy or cycles != seen:  # cycle ``seen`` ran at least since ``since``
                seen, since, wakes = (cycles if busy else -1), now, 0
                continue
            wakes += 1  # by wakes, not time: a whole process frozen (SIGSTOP) counts once
            if wakes >= 5 and not self._stop.is_set():
                self._trip(now - since)
                return

    def _trip(self, stuck_s: float) -> None:
        """The fault, the loop parked, the coil ramped to its safe value, ``on_stuck``."""
        loop = self.loop
        reason = (f"cycle stuck: cycle {loop.cycles} ran for {stuck_s * 1e3:.0f} ms "
                  f"({stuck_s / loop.period_s:.0f} periods) without finishing")
        device, loop.device = loop.device, _Parked()
        sup = loop.supervisor
        events = sup.events.total
        sup.fault(reason, sensor_trusted=False)
        if sup.events.total == events:  # already ramping or safe: the fault is still told
            sup.note("fault", reason)
        sup.fault_reason = sup.fault_reason or reason
        if device.name == "sim":  # its plant is the stuck thread's (maybe mid-integration)
            sup.note("info", "watchdog: the simulated rig is left to the stuck thread")
        else:
            lim = copy.copy(loop.limiter)  # the loop's own may be mid-update
            u, last = lim.u_v, math.nan
            try:
                while u != last:  # at the slew limit, until it moves no more
                    last, u = u, lim.limit(self.safe_u_v)
                    device.write(u)
                    time.sleep(loop.period_s)
                if sup.state == RAMP_DOWN:
                    sup.check_ramp(u)  # -> safe, "coil at safe value"
            except HalError as e:
                sup.note("info", f"watchdog: writing the safe value failed ({e}); the rig's "
                         "own watchdog holds the coil")
        self.on_stuck(reason)
