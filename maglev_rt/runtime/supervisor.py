"""Safety supervisor: the daemon's states, every transition with its reason, the safe ramp.

``starting -> [capturing ->] running -> landing -> ramp_down -> safe``: what each state does,
what ends it and the time it is allowed are in README, "Supervisor" (every fault case:
docs/faults.md). A fault sets ``fault_reason`` (exit 4; 3 when the rig never answered).
Transitions are appended to ``events``, a bounded ring (:class:`EventLog`) that counts what
it dropped.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass

from hal.base import STATUS_OK, STATUS_STALE, HalLinkLostError, HalRigFaultError, Sample
from maglev_rt.config.schema import SafetyConfig
from maglev_rt.control.codes import (
    CAPTURING,
    LANDING,
    RAMP_DOWN,
    RUNNING,
    SAFE,
    STARTING,
    STATE_NAMES,
)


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

    Producers: the control thread (state changes, faults) and the audit on the service
    threads (:mod:`maglev_rt.services.audit`); appends are serialised by a lock held for
    two assignments (the control thread appends only when something happens). Readers on
    other threads use :meth:`since` with an absolute index and learn how many they missed.
    Iterating gives the retained events, oldest first; ``len`` is their number;
    ``dropped`` what fell out of the ring.
    """

    def __init__(self, capacity: int = MAX_EVENTS) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.total = 0
        self._buf: list[Event | None] = [None] * capacity
        self._lock = threading.Lock()

    def append(self, event: Event) -> None:
        with self._lock:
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

    Parameters
    ----------
    limits : the ``[safety]`` section (kept as :attr:`limits`).
    period_s : loop period, s.

    Attributes
    ----------
    state : one of ``STARTING`` .. ``SAFE``.
    fault_reason : ``""`` or the reason of the first fault.
    stop_reason : reason of a normal stop request.
    landing_backup : True when the landing must use the backup (closed-form) controller.
    landing_capture : True when the landing continues with the capture law (a stop while
        capturing).
    capture_target_v : where the capture ends (the first reference value), V; set by the
        loop before the first sample.
    events : :class:`EventLog` of :class:`Event` (the last :data:`MAX_EVENTS`).
    answered : True once the device delivered a valid sample.
    no_answer : True when the start timed out before any valid sample (exit 3).
    link_lost : the first :class:`~hal.base.HalLinkLostError` (``None``: the link holds).
    """

    def __init__(self, limits: SafetyConfig, period_s: float) -> None:
        self.limits = limits
        self.period_s = period_s
        self.state = STARTING
        self.fault_reason = ""
        self.stop_reason = ""
        self.landing_backup = False
        self.answered = False
        self.no_answer = False
        self.link_lost: HalLinkLostError | None = None
        self._rig = False  # the device reports the rig's side (a rig link)
        self.landing_capture = False
        self.capture_target_v = 0.0
        self.events = EventLog()
        self._ref_v = 0.0  # the capture or landing reference of the last cycle
        self._ramp_t_ns = 0  # when that reference was computed
        self.ref_rate_v_per_s = 0.0  # and how fast it moves now (V/s)
        self._allowed_ns = 0  # time allowed in capturing / landing, from its start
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
        self._allowed_ns = -1  # capturing/landing: set by the first reference of the state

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
        elif self.state in (STARTING, CAPTURING, RUNNING, LANDING):
            self._to(RAMP_DOWN, f"fault: {reason}", "fault")

    def request_stop(self, reason: str) -> None:
        """A normal stop (command, signal, end of run): land, then ramp. A second stop
        while landing skips to the ramp."""
        if self.state in (RAMP_DOWN, SAFE):
            return
        if self.state == LANDING:
            self._to(RAMP_DOWN, f"stop: {reason} (second stop while landing: ramp now)",
                     "stop")
            return
        self.stop_reason = reason
        if self.state == RUNNING:
            self._to(LANDING, f"stop: {reason}", "stop")
        elif self.state == CAPTURING and self._ref_v < self.limits.landing_y_v:
            self.landing_capture = True
            self._to(LANDING, f"stop: {reason} (land with the capture law)", "stop")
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
        if not self.answered:
            return self._await_answer(sample, now_ns)
        if fresh:
            self._last_fresh_ns = now_ns
            self._rig = sample.rig_flags >= 0
        elif now_ns - self._last_fresh_ns > self._stale_ns and self.state not in (RAMP_DOWN, SAFE):
            self.fault(f"stale data: no fresh sample for "
                       f"{(now_ns - self._last_fresh_ns) * 1e-6:.1f} ms "
                       f"(timeout {lim.stale_timeout_s * 1e3:.1f} ms)", sensor_trusted=False)
            return False
        # stale but not yet timed out: the last value is reused
        if not ((fresh or sample.status == STATUS_STALE) and self._in_range(y)):
            self._bad += 1
            if self._bad >= lim.bad_sensor_samples and self.state not in (RAMP_DOWN, SAFE):
                self.fault(f"sensor: {self._bad} consecutive bad samples (last y={y!r} V, "
                           f"status {sample.status})", sensor_trusted=False)
            return False
        self._bad = 0
        if self.state in (RUNNING, LANDING, CAPTURING):
            # capturing: on the way up from the support the sphere is below the envelope,
            # only the magnet side of the envelope counts
            capturing = self.state == CAPTURING
            if lim.y_min_v <= y and (capturing or y <= lim.y_max_v):
                self._outside = 0
            else:
                self._outside += 1
                if self._outside >= lim.envelope_samples:
                    self.fault(f"envelope: y={y:.3f} V above the envelope's edge {lim.y_min_v}"
                               f" V while capturing for {self._outside} samples" if capturing
                               else f"envelope: y={y:.3f} V outside [{lim.y_min_v},"
                               f" {lim.y_max_v}] V for {self._outside} samples",
                               sensor_trusted=False)
                    return False
        elif self.state == STARTING:
            if lim.y_min_v <= y <= lim.y_max_v:
                self._to(RUNNING, f"first valid sample y={y:.3f} V")
            elif lim.start == "capture" and y > lim.y_max_v:
                self._ref_v = y
                self._to(CAPTURING, f"resting at y={y:.3f} V: capture to "
                         f"{self.capture_target_v:.3f} V at {lim.capture_rate_v_per_s} V/s")
            elif (now_ns - self._t0_ns) * 1e-9 > lim.start_timeout_s:
                self.fault(f"start: y={y:.3f} V not inside the envelope "
                           f"[{lim.y_min_v}, {lim.y_max_v}] V within "
                           f"{lim.start_timeout_s} s", sensor_trusted=False)
        return True

    def _in_range(self, y_v: float) -> bool:
        return math.isfinite(y_v) and self.limits.sensor_min_v <= y_v <= self.limits.sensor_max_v

    def _await_answer(self, sample: Sample, now_ns: int) -> bool:
        """``starting`` before the first valid sample: wait up to ``start_timeout_s``."""
        lim = self.limits
        y = sample.y_v
        if sample.status == STATUS_OK and self._in_range(y):
            self.answered = True
            self._last_fresh_ns = now_ns
            self._bad = 0
            return self.check_sample(sample, now_ns)
        if self.state == STARTING and (now_ns - self._t0_ns) * 1e-9 > lim.start_timeout_s:
            self.no_answer = True
            self.fault(f"rig not answering: no valid sample within {lim.start_timeout_s} s "
                       f"(last: y={y!r} V, status {sample.status})", sensor_trusted=False)
        return False

    def hal_error(self, where: str, err: BaseException) -> None:
        """A HAL read error counts as a bad sample; a write error, and a fault the rig link
        names (a restart, a clock step, the link lost), is a fault at once."""
        if isinstance(err, HalRigFaultError):
            if isinstance(err, HalLinkLostError):
                if self.link_lost is not None:
                    return
                self.link_lost = err
            if self.state in (RAMP_DOWN, SAFE):  # already going safe: not a new fault
                self.note("info", f"{err} (during {STATE_NAMES[self.state]})")
            else:
                self.fault(str(err), sensor_trusted=False)
        elif where == "read":
            self._bad += 1
            if self.state in (RAMP_DOWN, SAFE):  # already going safe: not a new fault
                if self._bad == self.limits.bad_sensor_samples:
                    self.note("info", f"HAL read error during {STATE_NAMES[self.state]}: {err}")
            elif self._bad >= self.limits.bad_sensor_samples:
                self.fault(f"HAL read error x{self._bad}: {err}", sensor_trusted=False)
        else:
            self.fault(f"HAL write error: {err}", sensor_trusted=False)

    # ------------------------------------------------- capturing and landing
    def _ramp(self, r_v: float, target_v: float, rate_v_per_s: float, margin_s: float) -> float:
        """``r_v`` moved toward ``target_v`` at ``rate_v_per_s`` for the time since the last
        call (one period on the first: skipped periods do not slow the ramp down). The first
        call in a state fixes the time it is allowed: distance / rate + ``margin_s``."""
        now = self._now_ns
        if self._allowed_ns < 0:
            self._allowed_ns = round((abs(target_v - r_v) / rate_v_per_s + margin_s) * 1e9)
            self._ramp_t_ns = now - round(self.period_s * 1e9)
        step = rate_v_per_s * (now - self._ramp_t_ns) * 1e-9
        self._ramp_t_ns = now
        if r_v < target_v:
            r = min(r_v + step, target_v)
            self.ref_rate_v_per_s = rate_v_per_s if r < target_v else 0.0
        else:
            r = max(r_v - step, target_v)
            self.ref_rate_v_per_s = -rate_v_per_s if r > target_v else 0.0
        self._ref_v = r
        return r

    def _overtime(self, now_ns: int) -> bool:
        return self._allowed_ns >= 0 and now_ns - self._state_since_ns > self._allowed_ns

    def capture_reference(self, r_v: float) -> float:
        """The reference during ``capturing``: ``r_v`` moved toward ``capture_target_v`` at
        ``capture_rate_v_per_s``."""
        lim = self.limits
        return self._ramp(r_v, self.capture_target_v, lim.capture_rate_v_per_s,
                          lim.start_timeout_s)

    def check_capture(self, y_v: float, r_v: float, now_ns: int) -> bool:
        """In ``capturing``: True (now ``running``) once at the target and settled; a fault
        once over the allowed time."""
        lim = self.limits
        target = self.capture_target_v
        if r_v == target and abs(y_v - target) <= lim.landing_tolerance_v:
            self._to(RUNNING, f"captured at y={y_v:.3f} V: the MPC takes over")
            return True
        if self._overtime(now_ns):
            self.fault(f"capture: not at {target:.3f} V within {self._allowed_ns * 1e-9:.2f} s "
                       f"(y={y_v:.3f} V)", sensor_trusted=False)
        return False

    def landing_reference(self, r_v: float) -> float:
        """The reference during ``landing``: ``r_v`` moved toward ``landing_y_v`` at
        ``landing_rate_v_per_s``."""
        lim = self.limits
        return self._ramp(r_v, lim.landing_y_v, lim.landing_rate_v_per_s, lim.landing_timeout_s)

    def check_landing(self, y_v: float, r_v: float, now_ns: int) -> None:
        """In ``landing``: go to ``ramp_down`` once landed, or after the allowed time.

        Landed: at the landing height (the reference there, the reading within
        ``landing_tolerance_v``), or at any moment lower than that inside the envelope,
        ``landing_y_v - landing_tolerance_v <= y <= y_max_v`` (the support is at larger
        readings, beyond ``y_max_v``): a mismatched rig that tracks with an offset, or whose
        driver cannot hold the sphere that low, is as low as the landing takes it, and the
        ramp sets it down from there. A reading beyond the envelope is the envelope's fault."""
        lim = self.limits
        if lim.landing_y_v - lim.landing_tolerance_v <= y_v <= lim.y_max_v:
            self._to(RAMP_DOWN, f"landed at y={y_v:.3f} V")
        elif self._overtime(now_ns):
            self._to(RAMP_DOWN, f"landing timeout ({self._allowed_ns * 1e-9:.2f} s) at "
                     f"y={y_v:.3f} V")

    def check_ramp(self, u_v: float) -> None:
        """In ``ramp_down``: ``safe`` once the written voltage is the safe value (a rig
        link that is lost, or silent: written, and held by the rig's watchdog)."""
        safe = self.limits.safe_u_v
        if abs(u_v - safe) <= 1e-12:
            silent_ms = (self._now_ns - self._last_fresh_ns) * 1e-6
            if self.link_lost is not None:
                self._to(SAFE, f"coil: the link is lost, {self.link_lost.holder}")
            elif self._rig and silent_ms > self.limits.stale_timeout_s * 1e3:
                self._to(SAFE, f"coil at safe value {safe} V written, but the rig has sent "
                         f"nothing for {silent_ms:.0f} ms: if the link is lost, "
                         f"{HalLinkLostError.holder}")
            else:
                self._to(SAFE, f"coil at safe value {safe} V")
