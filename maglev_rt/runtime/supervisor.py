"""Safety supervisor: the daemon's states, every transition with its reason, the safe ramp.

States
------
``starting``  device open, waiting for a fresh, valid sample inside the envelope.
``running``   the MPC is in control.
``landing``   a stop was asked (command, signal, end of run) or the controller is failing
              while the sensor is still trustworthy (deadline/solver streak): the sphere is
              lowered under control to ``landing_y_v``, then ``ramp_down``.
``ramp_down`` the coil voltage ramps to ``safe_u_v`` at the slew limit (immediately on a
              sensor, HAL or envelope fault, where the sensor cannot be trusted).
``safe``      ``safe_u_v`` reached and held; the loop ends.

A fault sets ``fault_reason``; the daemon then exits with code 4 (0 for a normal stop).
Transitions are appended to ``events`` (allocation only when something happens) for the
telemetry thread and the summary: a bounded ring (:class:`EventLog`, the last
:data:`MAX_EVENTS`) that counts what it dropped.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

from hal.base import STATUS_OK, STATUS_STALE, Sample

STARTING, RUNNING, LANDING, RAMP_DOWN, SAFE = range(5)
STATE_NAMES = ("starting", "running", "landing", "ramp_down", "safe")


@dataclass(frozen=True)
class SafetyLimits:
    """The supervisor's limits (from ``[safety]`` of the config).

    Attributes
    ----------
    y_min_v, y_max_v : envelope of the measured gap, V.
    envelope_samples : consecutive samples outside the envelope before a fault.
    sensor_min_v, sensor_max_v : valid sensor range, V; outside (or NaN, or an invalid
        status) a sample is bad.
    bad_sensor_samples : consecutive bad samples (or read errors) before a fault.
    stale_timeout_s : longest time without a fresh sample, s.
    safe_u_v : coil voltage of the safe state, V.
    landing_y_v, landing_tolerance_v, landing_timeout_s : the controlled descent.
    landing_rate_v_per_s : how fast the landing reference moves, V/s.
    start_timeout_s : longest wait in ``starting``, s.
    """

    y_min_v: float = -2.0
    y_max_v: float = 2.0
    envelope_samples: int = 3
    sensor_min_v: float = -10.0
    sensor_max_v: float = 10.0
    bad_sensor_samples: int = 3
    stale_timeout_s: float = 0.02
    safe_u_v: float = -3.0
    landing_y_v: float = 1.5
    landing_tolerance_v: float = 0.05
    landing_timeout_s: float = 2.0
    landing_rate_v_per_s: float = 1.0
    start_timeout_s: float = 1.0


@dataclass(frozen=True)
class Event:
    """One supervisor transition or notable event."""

    cycle: int
    t_s: float
    kind: str  # "state", "fault", "stop", "setpoint", "fallback", "info"
    state_from: str
    state_to: str
    reason: str


#: Events kept by a supervisor's :class:`EventLog` (older ones are dropped, and counted).
MAX_EVENTS = 4096


class EventLog:
    """The last ``capacity`` events, in order; ``total`` counts every event ever appended.

    Single producer (the control thread); readers on other threads use :meth:`since`
    with an absolute index and learn how many they missed. Iterating gives the retained
    events, oldest first; ``len`` is their number; ``dropped`` what fell out of the ring.
    """

    def __init__(self, capacity: int = MAX_EVENTS) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.total = 0
        self._buf: list[Event | None] = [None] * capacity

    def append(self, event: Event) -> None:
        self._buf[self.total % self.capacity] = event
        self.total += 1

    @property
    def dropped(self) -> int:
        """Events that left the ring."""
        return max(0, self.total - self.capacity)

    def since(self, start: int) -> tuple[list[Event], int, int]:
        """Events ``start <= i < total``: ``(events, missed, next_start)``; ``missed`` of
        them had already left the ring."""
        n = self.total
        lo = max(start, n - self.capacity)
        out = [self._buf[i % self.capacity] for i in range(lo, n)]
        # a lap during the copy (more than ``capacity`` events meanwhile) cannot tear an
        # Event (immutable); the overwritten ones are counted as missed
        lo2 = max(lo, self.total - self.capacity)
        events = [e for e in out[lo2 - lo:] if e is not None]
        return events, lo2 - start, n

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    def __iter__(self) -> Iterator[Event]:
        return iter(self.since(0)[0])

    def __getitem__(self, i: int) -> Event:
        return list(self)[i]


class Supervisor:
    """The state machine. Called from the control thread once per cycle.

    Attributes
    ----------
    state : one of ``STARTING`` .. ``SAFE``.
    fault_reason : ``""`` or the reason of the first fault.
    stop_reason : reason of a normal stop request.
    landing_backup : True when the landing must use the backup (closed-form) controller.
    events : :class:`EventLog` of :class:`Event` (the last :data:`MAX_EVENTS`).
    """

    def __init__(self, limits: SafetyLimits, period_s: float) -> None:
        self.limits = limits
        self.period_s = period_s
        self.state = STARTING
        self.fault_reason = ""
        self.stop_reason = ""
        self.landing_backup = False
        self.events = EventLog()
        self._bad = 0
        self._outside = 0
        self._last_fresh_ns = -1
        self._t0_ns = -1
        self._state_since_ns = 0
        self._now_ns = 0
        self.cycle = 0
        self.t_s = 0.0
        self._stale_ns = int(limits.stale_timeout_s * 1e9)

    # ------------------------------------------------------------ transitions
    def _to(self, state: int, reason: str, kind: str = "state") -> None:
        self.events.append(Event(self.cycle, self.t_s, kind, STATE_NAMES[self.state],
                                 STATE_NAMES[state], reason))
        self.state = state
        self._state_since_ns = self._now_ns

    def note(self, kind: str, reason: str) -> None:
        """Record an event without a state change (setpoint, fallback streak, info)."""
        name = STATE_NAMES[self.state]
        self.events.append(Event(self.cycle, self.t_s, kind, name, name, reason))

    def fault(self, reason: str, sensor_trusted: bool) -> None:
        """A fault: land under control if the sensor is trusted and we are flying, else
        ramp at once. Only the first fault is kept as ``fault_reason``."""
        if self.state == SAFE:
            return
        if not self.fault_reason:
            self.fault_reason = reason
        if sensor_trusted and self.state == RUNNING:
            self.landing_backup = True
            self._to(LANDING, f"fault: {reason}", "fault")
        elif self.state in (STARTING, RUNNING, LANDING):
            self._to(RAMP_DOWN, f"fault: {reason}", "fault")

    def request_stop(self, reason: str) -> None:
        """A normal stop (command, signal, end of run): land, then ramp."""
        if self.state in (LANDING, RAMP_DOWN, SAFE):
            return
        self.stop_reason = reason
        if self.state == RUNNING:
            self._to(LANDING, f"stop: {reason}", "stop")
        else:
            self._to(RAMP_DOWN, f"stop: {reason}", "stop")

    # ------------------------------------------------------------- per cycle
    def tick(self, cycle: int, now_ns: int) -> None:
        """Start of a cycle: bookkeeping of time."""
        self.cycle = cycle
        self._now_ns = now_ns
        if self._t0_ns < 0:
            self._t0_ns = now_ns
            self._last_fresh_ns = now_ns
            self._state_since_ns = now_ns
        self.t_s = (now_ns - self._t0_ns) * 1e-9

    def check_sample(self, sample: Sample, now_ns: int) -> bool:
        """Judge this cycle's sample; may fault. Returns True if it may be used."""
        lim = self.limits
        y = sample.y_v
        fresh = sample.status == STATUS_OK
        if fresh:
            self._last_fresh_ns = now_ns
        elif now_ns - self._last_fresh_ns > self._stale_ns and self.state not in (RAMP_DOWN, SAFE):
            self.fault(f"stale data: no fresh sample for "
                       f"{(now_ns - self._last_fresh_ns) * 1e-6:.1f} ms "
                       f"(timeout {lim.stale_timeout_s * 1e3:.1f} ms)", sensor_trusted=False)
            return False
        good = fresh and math.isfinite(y) and lim.sensor_min_v <= y <= lim.sensor_max_v
        if sample.status == STATUS_STALE:  # stale but not yet timed out: reuse last value
            good = math.isfinite(y) and lim.sensor_min_v <= y <= lim.sensor_max_v
        if not good:
            self._bad += 1
            if self._bad >= lim.bad_sensor_samples and self.state not in (RAMP_DOWN, SAFE):
                self.fault(f"sensor: {self._bad} consecutive bad samples (last y={y!r} V, "
                           f"status {sample.status})", sensor_trusted=False)
            return False
        self._bad = 0
        if self.state in (RUNNING, LANDING):
            if lim.y_min_v <= y <= lim.y_max_v:
                self._outside = 0
            else:
                self._outside += 1
                if self._outside >= lim.envelope_samples:
                    self.fault(f"envelope: y={y:.3f} V outside [{lim.y_min_v}, {lim.y_max_v}] V "
                               f"for {self._outside} samples", sensor_trusted=False)
                    return False
        elif self.state == STARTING:
            if lim.y_min_v <= y <= lim.y_max_v:
                self._to(RUNNING, f"first valid sample y={y:.3f} V")
            elif (now_ns - self._t0_ns) * 1e-9 > lim.start_timeout_s:
                self.fault(f"start: y={y:.3f} V not inside the envelope "
                           f"[{lim.y_min_v}, {lim.y_max_v}] V within "
                           f"{lim.start_timeout_s} s", sensor_trusted=False)
        return True

    def hal_error(self, where: str, err: BaseException) -> None:
        """A HAL read error counts as a bad sample; a write error is a fault at once."""
        if where == "read":
            self._bad += 1
            if self.state in (RAMP_DOWN, SAFE):  # already going safe: not a new fault
                if self._bad == self.limits.bad_sensor_samples:
                    self.note("info", f"HAL read error during {STATE_NAMES[self.state]}: {err}")
            elif self._bad >= self.limits.bad_sensor_samples:
                self.fault(f"HAL read error x{self._bad}: {err}", sensor_trusted=False)
        else:
            self.fault(f"HAL write error: {err}", sensor_trusted=False)

    def landing_reference(self, r_v: float) -> float:
        """The reference during ``landing``: ``r_v`` moved toward ``landing_y_v`` at
        ``landing_rate_v_per_s``."""
        lim = self.limits
        step = lim.landing_rate_v_per_s * self.period_s
        target = lim.landing_y_v
        if r_v < target:
            return min(r_v + step, target)
        return max(r_v - step, target)

    def check_landing(self, y_v: float, r_v: float, now_ns: int) -> None:
        """In ``landing``: go to ``ramp_down`` once landed, or after the landing timeout."""
        lim = self.limits
        if r_v == lim.landing_y_v and abs(y_v - lim.landing_y_v) <= lim.landing_tolerance_v:
            self._to(RAMP_DOWN, f"landed at y={y_v:.3f} V")
        elif (now_ns - self._state_since_ns) * 1e-9 > lim.landing_timeout_s:
            self._to(RAMP_DOWN, f"landing timeout ({lim.landing_timeout_s} s) at y={y_v:.3f} V")

    def check_ramp(self, u_v: float) -> None:
        """In ``ramp_down``: ``safe`` once the written voltage is the safe value."""
        if abs(u_v - self.limits.safe_u_v) <= 1e-12:
            self._to(SAFE, f"coil at safe value {self.limits.safe_u_v} V")
