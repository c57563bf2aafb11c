"""The simulated rig: a real :class:`~hal.base.Device` backend (registry name ``"sim"``).

What is simulated
-----------------
* **Plant**: the nonlinear eq. (3) of the paper, ``y'' = gamma g - K i^2 gamma^3 /
  (m (y - y0)^2)`` with ``i = max(rho_i u + i0, 0)`` (as
  :func:`maglev_rt.control.plant.accel_v_per_s2`, ``K`` times ``k_scale`` for model
  mismatch), integrated by :mod:`hal.sim_plant` (RK4 in sub-steps of at most ``max_step_s``)
  from the last integration time to ``now_ns()`` on every :meth:`SimRig.read` and
  :meth:`SimRig.write`, so it works with any clock: real time with irregular reads (a
  stalled host's gap is integrated as it was, up to its last :data:`MAX_GAP_S`), or a
  virtual clock (one period per cycle).
* **Mechanical stops** (both inelastic): a support at ``y = floor_y_v`` (larger ``y`` is a
  larger gap) catches the falling sphere, which rests there while the magnet pulls less
  than gravity and lifts off as soon as it pulls more; at zero gap (``y = y0``) the sphere
  sticks to the magnet for good (the model's force is infinite there for any current the
  driver can make; on the real rig someone has to take it off): ``touched_magnet``.
* **Actuator** (the coil driver), always acting whatever is written: the command is
  saturated to ``[u_min_v, u_max_v]``, then

  - ``"continuous-slew"``: the driver output moves from its value at the time of the write
    toward the saturated command at ``slew_v_per_s``, linearly in time, then holds. The
    integrator splits its sub-steps at the instant the ramp ends, so the input is smooth
    within every RK4 step and is evaluated exactly at every stage time. A step of ``du``
    is reached exactly ``|du| / slew_v_per_s`` after the write.
  - ``"per-sample-limiter"``: at the write the applied input jumps to
    ``clip(cmd_sat, u_applied - slew*period, u_applied + slew*period)`` and is held (ZOH),
    whatever the actual time between writes.

  ``slew_v_per_s = inf`` disables the rate limit (saturation still acts). With
  ``input_delay_s > 0`` a command acts that long after its write (a slow driver or link:
  the integrator splits its sub-steps at the instant it arrives).
* **Mismatch** (the rig is never the model): ``K`` times ``k_scale``, ``i0`` times
  ``i0_scale``, a sensor map ``sensor_gain * y_true + sensor_offset_v`` (a calibration
  off by a gain about 0 V and an offset) and the input delay; all default to the nominal.
* **Sensor**: ``sensor_gain * y_true + sensor_offset_v + noise`` clipped to
  ``[sensor_min_v, sensor_max_v]``, noise
  seeded Gaussian with std ``noise_std_v``, drawn in blocks into a preallocated buffer
  (one draw per :meth:`SimRig.read` call, faulty or not, so the noise sequence does not
  depend on injected faults).

Time origin and initial state
-----------------------------
The simulation starts at the first :meth:`SimRig.open` (``t_s = 0``), at rest
(``ydot = initial_ydot_v_per_s``, default 0) at ``initial_y_v`` with the driver output at
``initial_u_v``. ``initial_u_v=None`` means the *nominal* equilibrium input
:func:`maglev_rt.control.plant.equilibrium_u_v` of ``params`` at ``initial_y_v``, without
``k_scale``: the paper starts every run "at rest at y = 0 with u = u_bar", and with a
mismatched plant (section 5.3) that input does not hold the sphere. Time while the device
is closed keeps running: a re-``open`` integrates the gap with the held input.

Fault injection (deterministic)
-------------------------------
:meth:`SimRig.inject_fault` schedules one: active after ``after_reads`` further reads (any
outcome), for ``count`` reads (``"write_error"``: writes; ``None``: forever). Kinds:

* ``"nan"``: ``y_v = NaN`` with ``STATUS_OK`` (a device that lies; the supervisor must check);
* ``"out_of_range"``: ``y_v = value_v`` (default ``sensor_max_v + 1``) with ``STATUS_OK``;
* ``"stale"``: ``STATUS_STALE``, the previous sample's ``y_v``, ``t_ns``, ``seq`` repeated;
* ``"invalid"``: ``STATUS_INVALID`` with a fresh ``seq`` and the measured ``y_v``;
* ``"stuck"``: a frozen sensor: fresh samples (``STATUS_OK``, new ``seq`` and ``t_ns``)
  whose ``y_v`` is ``value_v``, or (default) the last reading before the fault, to the
  last bit;
* ``"delay"``: fresh samples that are ``delay_s`` old (default one period): ``y_v`` and
  ``t_ns`` of the newest earlier reading taken at least ``delay_s`` ago (a late link);
* ``"read_error"``: :meth:`SimRig.read` raises :class:`~hal.base.HalReadError`;
* ``"write_error"``: :meth:`SimRig.write` raises :class:`~hal.base.HalWriteError` and the
  command is not applied (the previous one keeps acting).

Injecting a kind again replaces its previous schedule; :meth:`SimRig.clear_faults` removes
all. If several read faults are active at once one read shows the first of
``read_error, stale, invalid, nan, out_of_range, stuck, delay``; every active one counts
the read.
The physics advances on every read and write whatever the fault.

Real-time discipline: :meth:`SimRig.read` and :meth:`SimRig.write` do plain float
arithmetic and fill the caller's :class:`~hal.base.Sample`; no arrays or other objects
survive a call (tested with ``tracemalloc``). ``hal`` imports only ``maglev_rt.control.plant``.

One piece (over 450 lines): the actuator model and the fault injection act on the same
state at every read and write; the plant's integration is :mod:`hal.sim_plant`'s.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from operator import attrgetter

import numpy as np

from hal.base import (
    STATUS_INVALID,
    STATUS_OK,
    STATUS_STALE,
    Device,
    HalReadError,
    HalRigFaultError,
    HalWriteError,
    NowNs,
    Sample,
)
from hal.sim_plant import Plant
from maglev_rt.control.plant import PlantParams, equilibrium_u_v

#: Actuator models of :class:`SimRig`.
ACTUATOR_MODES = ("continuous-slew", "per-sample-limiter")
#: Fault kinds of :meth:`SimRig.inject_fault`.
FAULT_KINDS = ("stuck", "nan", "out_of_range", "stale", "invalid", "read_error",
               "write_error", "delay")

# Read faults in priority order (index into SimRig._faults), then the write fault.
_FAULT_INDEX = {k: i for i, k in enumerate(("read_error", "stale", "invalid", "nan",
                                             "out_of_range", "stuck", "delay", "write_error"))}
_READ_ERROR, _STALE, _INVALID, _NAN, _OUT_OF_RANGE, _STUCK, _DELAY, _WRITE_ERROR = range(8)
_HISTORY = 256  # past readings kept for "delay" (a power of two)
#: The longest stretch one read or write integrates, s: a longer gap (a stalled or suspended
#: host on the real clock) integrates only its last second, with the input of that second.
#: An uncontrolled sphere is on its support or on the magnet long before (a fall takes
#: ~40 ms), so the state is the same, and the sub-steps stay bounded (2,000 at 0.5 ms).
MAX_GAP_S = 1.0
_PENDING = 64  # commands in flight with input_delay_s > 0 (a ring; more: the oldest acts)
#: Longest ``input_delay_s`` of :class:`SimRig`, s.
MAX_INPUT_DELAY_S = 0.1


class SimRig(Device):
    """Simulated Feedback maglev rig: nonlinear plant, coil driver, sensor, faults.

    Parameters (keyword-only)
    -------------------------
    params : physical parameters (nominal; the plant uses ``K * k_scale``).
    now_ns : clock in monotonic ns (``time.monotonic_ns`` or a virtual clock's ``now``).
    period_s : sample period in s (used by ``"per-sample-limiter"`` only).
    actuator : ``"continuous-slew"`` or ``"per-sample-limiter"`` (module docstring).
    u_min_v, u_max_v : driver input saturation in V.
    slew_v_per_s : driver rate limit in V/s, > 0 (``math.inf``: none).
    noise_std_v, seed : sensor noise std in V and its seed.
    k_scale : plant ``K`` multiplier (model mismatch, paper 5.3).
    i0_scale : plant ``i0`` multiplier (the driver's bias current off).
    sensor_gain, sensor_offset_v : the sensor reads ``sensor_gain * y_true +
        sensor_offset_v`` (plus noise), V.
    input_delay_s : time from a write to the driver acting on it, s (>= 0, at most
        :data:`MAX_INPUT_DELAY_S`).
    sensor_min_v, sensor_max_v : sensor output range in V; readings are clipped to it.
    floor_y_v : sensor voltage of the support the sphere falls onto (``None``: no floor).
    initial_y_v, initial_ydot_v_per_s : initial state (V, V/s).
    initial_u_v : initial driver output in V; ``None``: ``u_bar(initial_y_v)`` of the model
        (``start_input = "model"``, the paper's start) or of the mismatched plant itself
        (``"plant"``: the sphere held there, as by a controller already flying it), or
        ``u_min_v`` (coil off) when the sphere starts on its support.
    max_step_s : largest RK4 sub-step in s.
    watchdog_s : the rig's watchdog in s (0: none): from the first write on, a gap of more
        than ``watchdog_s`` between writes turns the driver to ``u_min_v`` (coil off) at
        that instant, as the rig's firmware does, and the next :meth:`read` raises
        :class:`~hal.base.HalRigFaultError` saying so: a stalled host loses the sphere
        here as on the rig (the sim takes commands again after it).
    noise_block : number of normal deviates drawn per refill of the noise buffer.
    fault, fault_after_s, fault_duration_s, fault_value_v, fault_delay_s : a fault
        scheduled at once (:meth:`inject_fault`; the ``[hal.sim]`` keys of the same names,
        times in periods): ``"none"`` for none; a duration, value or delay of 0 stands for
        "until the end", the kind's default value and one period.

    The keywords from ``period_s`` to ``max_step_s`` are required: the session passes the
    ``[hal.sim]`` section itself (its keys are these names) with the ``[rig]`` limits.
    """

    name = "sim"

    def __init__(
        self,
        *,
        params: PlantParams | None = None,
        now_ns: NowNs = time.monotonic_ns,
        period_s: float,
        actuator: str,
        u_min_v: float,
        u_max_v: float,
        slew_v_per_s: float,
        noise_std_v: float,
        seed: int,
        k_scale: float,
        sensor_min_v: float,
        sensor_max_v: float,
        floor_y_v: float | None,
        initial_y_v: float,
        max_step_s: float,
        initial_u_v: float | None = None,
        initial_ydot_v_per_s: float = 0.0,
        noise_block: int = 4096,
        fault: str = "none",
        fault_after_s: float = 0.0,
        fault_duration_s: float = 0.0,
        fault_value_v: float = 0.0,
        fault_delay_s: float = 0.0,
        watchdog_s: float = 0.0,
        i0_scale: float = 1.0,
        sensor_gain: float = 1.0,
        sensor_offset_v: float = 0.0,
        input_delay_s: float = 0.0,
        start_input: str = "model",
    ) -> None:
        p = params if params is not None else PlantParams()
        pp = replace(p.scaled_k(k_scale), i0_a=p.i0_a * i0_scale)  # the plant's own
        on_support = floor_y_v is not None and initial_y_v == floor_y_v
        if initial_u_v is not None:
            u0 = float(initial_u_v)
        else:
            u0 = float(u_min_v) if on_support else equilibrium_u_v(
                pp if start_input == "plant" else p, initial_y_v)
        floor = math.inf if floor_y_v is None else float(floor_y_v)
        checks = (
            (start_input in ("model", "plant"),
             f"start_input={start_input!r}: expected 'model' or 'plant'"),
            (actuator in ACTUATOR_MODES,
             f"actuator={actuator!r}: expected one of {ACTUATOR_MODES}"),
            (period_s > 0.0, f"period_s={period_s} must be > 0"),
            (u_min_v < u_max_v, f"u_min_v={u_min_v} must be < u_max_v={u_max_v}"),
            (slew_v_per_s > 0.0, f"slew_v_per_s={slew_v_per_s} must be > 0"),
            (noise_std_v >= 0.0, f"noise_std_v={noise_std_v} must be >= 0"),
            (k_scale > 0.0, f"k_scale={k_scale} must be > 0"),
            (i0_scale >= 0.0, f"i0_scale={i0_scale} must be >= 0"),
            (sensor_gain > 0.0, f"sensor_gain={sensor_gain} must be > 0"),
            (0.0 <= input_delay_s <= MAX_INPUT_DELAY_S,
             f"input_delay_s={input_delay_s} must be within [0, {MAX_INPUT_DELAY_S}] s"),
            (sensor_min_v < sensor_max_v,
             f"sensor_min_v={sensor_min_v} must be < sensor_max_v={sensor_max_v}"),
            (max_step_s > 0.0, f"max_step_s={max_step_s} must be > 0"),
            (watchdog_s >= 0.0, f"watchdog_s={watchdog_s} must be >= 0"),
            (noise_block >= 1, f"noise_block={noise_block} must be >= 1"),
            (initial_y_v > p.y0_v,
             f"initial_y_v={initial_y_v} must be above the magnet y0={p.y0_v}"),
            (floor > p.y0_v, f"floor_y_v={floor_y_v} must be above the magnet y0={p.y0_v}"),
            (not initial_y_v > floor,
             f"initial_y_v={initial_y_v} is below the floor floor_y_v={floor_y_v}"),
            (u_min_v <= u0 <= u_max_v,
             f"initial u={u0} V outside [u_min_v, u_max_v]=[{u_min_v}, {u_max_v}]"),
        )
        errors = [msg for ok, msg in checks if not ok]
        if errors:
            raise ValueError("SimRig: " + "; ".join(errors))

        self._now_ns = now_ns
        self.period_s = float(period_s)
        self._continuous = actuator == "continuous-slew"
        self.u_min_v = float(u_min_v)
        self.u_max_v = float(u_max_v)
        self.slew_v_per_s = float(slew_v_per_s)
        self._du_max_v = self.slew_v_per_s * self.period_s
        self.noise_std_v = float(noise_std_v)
        self.sensor_min_v = float(sensor_min_v)
        self.sensor_max_v = float(sensor_max_v)
        self.sensor_gain = float(sensor_gain)
        self.sensor_offset_v = float(sensor_offset_v)

        # The compiled plant (hal.sim_plant) with precomputed physics:
        # a = cg - ck * i^2 / (y - y0)^2, i = max(rho u + i0, 0).
        self._plant = Plant(
            pp.gamma_v_per_m * pp.g_m_per_s2,
            pp.k_n_m2_per_a2 * pp.gamma_v_per_m**3 / pp.m_kg, pp.rho_i_a_per_v, pp.i0_a,
            pp.y0_v, floor, float(max_step_s),
            float(initial_y_v), float(initial_ydot_v_per_s),
            on_support and initial_ydot_v_per_s == 0.0)
        #: Who integrates the plant (the run summary's ``sim_kernel``): always ``"c"``.
        self.kernel_name = "c"

        # Time (ns on the device clock). _origin_ns is set by the first read or write.
        self._origin_ns: int | None = None
        self._t_ns = 0

        # Actuator: output u(t) = target if e >= dur else from + rate * e,
        # e = (t_ns - t_cmd_ns) / 1e9 seconds since the last applied write.
        self._u_written = u0
        self._u_target = u0
        self._u_from = u0
        self._rate = 0.0
        self._dur_s = 0.0
        self._t_cmd_ns = 0
        self._watchdog_ns = round(watchdog_s * 1e9)
        self._commanded = False  # the watchdog runs from the first command on (as the rig's)
        self._tripped_ns = -1  # when the watchdog tripped, until the next read reports it
        self._watchdog_trips = 0
        # Commands in flight (input_delay_s > 0): a ring of (when it acts, ns; the command)
        self._delay_cmd_ns = round(float(input_delay_s) * 1e9)
        self._pend_t = [0] * _PENDING
        self._pend_u = [0.0] * _PENDING
        self._pend_head = self._pend_n = 0

        # Sensor noise.
        self._rng = np.random.default_rng(int(seed))
        self._noise = np.empty(int(noise_block))
        self._noise_idx = int(noise_block)

        # Last delivered sample (for "stale").
        self._seq = -1
        self._last_y = math.nan
        self._last_t_ns = 0
        self._last_rx_ns = 0
        self._last_seq = -1

        # Faults: per kind [armed_at_reads, remaining] (remaining -1: forever, 0: off).
        self._faults = [[0, 0] for _ in range(8)]
        self._read_faults_on = False  # any read fault scheduled or active (else reads skip)
        self._out_of_range_v = self.sensor_max_v + 1.0
        self._stuck_value_v: float | None = None  # None: freeze the last reading
        self._stuck_y_v = math.nan  # the frozen reading while "stuck" is active
        self._stuck_active = False
        self._delay_ns = round(self.period_s * 1e9)
        # readings as measured (t_ns, y_v), newest at _hist_n - 1, for "delay"
        self._hist_t = np.zeros(_HISTORY, dtype=np.int64)
        self._hist_y = np.full(_HISTORY, math.nan)
        self._hist_n = 0

        self._open = False
        self._reads = 0
        self._writes = 0
        self._faults_injected = 0
        self._faulted_reads = 0
        self._faulted_writes = 0
        if fault != "none":
            per = self.period_s
            self.inject_fault(fault, after_reads=round(fault_after_s / per),
                              count=max(1, round(fault_duration_s / per)) if fault_duration_s
                              else None, value_v=fault_value_v or None,
                              delay_s=fault_delay_s or None)

    # ------------------------------------------------------------------ life cycle
    def open(self) -> None:
        """Accept reads and writes; a re-open catches up with the time spent closed. The
        simulation clock starts at the first read or write, not here."""
        self._open = True
        self.idle()

    def _catch_up(self, now: int) -> None:
        """Integrate to ``now``; the first call (the first read or write) starts the clock."""
        if self._origin_ns is None:
            self._origin_ns = now
            self._t_ns = now
            self._t_cmd_ns = now
        else:
            self._advance_to(now)

    def close(self) -> None:
        """Stop accepting reads and writes. Safe to call twice."""
        self._open = False

    # ------------------------------------------------------------------ physics
    def _advance_to(self, t_ns: int) -> None:
        """Integrate the plant from the last integration time to ``t_ns`` (the real time
        elapsed, whatever it is: a virtual clock moves one period per cycle; at most the
        last :data:`MAX_GAP_S` of a longer gap); a delayed command that arrives on the way
        acts from its arrival on, and the rig's watchdog trips where it is due."""
        if t_ns <= self._t_ns:
            return
        while self._pend_n and self._pend_t[self._pend_head] <= t_ns:
            i = self._pend_head
            self._watchdog_until(self._pend_t[i])
            self._integrate_to(self._pend_t[i])
            self._apply(self._pend_t[i], self._pend_u[i])
            self._pend_head = (i + 1) % _PENDING
            self._pend_n -= 1
        self._watchdog_until(t_ns)
        self._integrate_to(t_ns)

    def _watchdog_until(self, t_ns: int) -> None:
        """The rig's watchdog, if it is due before ``t_ns``: the coil off at its instant."""
        trip_ns = self._t_cmd_ns + self._watchdog_ns
        if self._commanded and t_ns > trip_ns:
            self._integrate_to(max(trip_ns, self._t_ns))  # the last command acts until then
            self._apply(trip_ns, self.u_min_v)
            self._commanded = False  # until the next command arrives
            self._tripped_ns = trip_ns
            self._watchdog_trips += 1

    def _integrate_to(self, t_ns: int) -> None:
        if t_ns <= self._t_ns:
            return
        e1 = (t_ns - self._t_cmd_ns) / 1e9
        e0 = max((self._t_ns - self._t_cmd_ns) / 1e9, e1 - MAX_GAP_S)
        self._plant.advance(e0, e1, self._u_from, self._rate, self._dur_s, self._u_target)
        self._t_ns = t_ns

    def _u_at(self, t_ns: int) -> float:
        e = (t_ns - self._t_cmd_ns) / 1e9
        if e >= self._dur_s:
            return self._u_target
        return self._u_from + self._rate * e

    def idle(self) -> None:
        """Integrate the plant to now while the loop waits, so the next read integrates only
        the time since (a real rig's physics cost the host nothing; without this a read
        on the real clock integrates a whole period, ~10 RK4 sub-steps, on the cycle)."""
        if self._open and self._origin_ns is not None:
            self._advance_to(self._now_ns())

    def advance_to_now(self) -> None:
        """Integrate to ``now_ns()`` without reading (for tests and metrics); on an open
        device that has not started yet, this starts the simulation clock now."""
        if self._origin_ns is not None or self._open:
            self._catch_up(self._now_ns())

    # ------------------------------------------------------------------ faults
    def inject_fault(
        self, kind: str, after_reads: int = 0, count: int | None = None,
        value_v: float | None = None, delay_s: float | None = None,
    ) -> None:
        """Schedule a fault (see the module docstring).

        Parameters
        ----------
        kind : one of :data:`FAULT_KINDS`.
        after_reads : number of further reads that are still normal, >= 0.
        count : number of faulty reads (writes for ``"write_error"``), >= 1; ``None``: forever.
        value_v : the reading of ``"out_of_range"`` and ``"stuck"`` (``None``: their default).
        delay_s : the samples' age for ``"delay"``, s (``None``: one period; at most 255).
        """
        if kind not in _FAULT_INDEX:
            raise ValueError(f"fault kind {kind!r}: expected one of {FAULT_KINDS}")
        if after_reads < 0:
            raise ValueError(f"after_reads={after_reads} must be >= 0")
        if count is not None and count < 1:
            raise ValueError(f"count={count} must be >= 1 or None")
        if kind == "out_of_range":
            self._out_of_range_v = self.sensor_max_v + 1.0 if value_v is None else float(value_v)
        elif kind == "stuck":
            self._stuck_value_v = None if value_v is None else float(value_v)
            self._stuck_active = False
        elif kind == "delay":
            d = self.period_s if delay_s is None else float(delay_s)
            if not 0.0 < d <= (_HISTORY - 1) * self.period_s:
                raise ValueError(f"delay_s={delay_s} must be within (0, "
                                 f"{(_HISTORY - 1) * self.period_s:g}] s")
            self._delay_ns = round(d * 1e9)
        f = self._faults[_FAULT_INDEX[kind]]
        f[0] = self._reads + int(after_reads)
        f[1] = -1 if count is None else int(count)
        self._faults_injected += 1
        self._read_faults_on = any(g[1] != 0 for g in self._faults[:_WRITE_ERROR])

    def clear_faults(self) -> None:
        """Remove every scheduled or active fault."""
        for f in self._faults:
            f[1] = 0
        self._read_faults_on = False

    def _take_read_fault(self) -> int:
        """Consume the active read faults for this read; return the shown one or -1."""
        shown = -1
        reads = self._reads
        for k in range(_WRITE_ERROR):
            f = self._faults[k]
            if f[1] != 0 and reads > f[0]:
                if f[1] > 0:
                    f[1] -= 1
                if shown < 0:
                    shown = k
        self._read_faults_on = any(g[1] != 0 for g in self._faults[:_WRITE_ERROR])
        return shown

    # ------------------------------------------------------------------ I/O
    def read(self, out: Sample) -> None:
        """Integrate to now and fill ``out`` (``y_v`` in V, ``t_ns``, ``rx_ns``, ``seq``,
        ``status``).

        Raises
        ------
        HalReadError
            Before :meth:`open`, after :meth:`close`, or on an injected ``"read_error"``.
        """
        if not self._open:
            raise HalReadError("sim: read() on a device that is not open")
        now = rx_ns = self._now_ns()
        self._catch_up(now)
        self._reads += 1
        if self._tripped_ns >= 0:
            since_ms = (now - self._tripped_ns + self._watchdog_ns) / 1e6
            self._tripped_ns = -1
            raise HalRigFaultError(
                f"rig watchdog: no command for {since_ms:.0f} ms (watchdog "
                f"{self._watchdog_ns / 1e6:.0f} ms), the rig turned the coil off")
        y = self._plant.y * self.sensor_gain + self.sensor_offset_v
        if self.noise_std_v > 0.0:
            if self._noise_idx >= self._noise.shape[0]:
                self._rng.standard_normal(out=self._noise)
                self._noise_idx = 0
            y += self.noise_std_v * float(self._noise[self._noise_idx])
            self._noise_idx += 1
        if y < self.sensor_min_v:
            y = self.sensor_min_v
        elif y > self.sensor_max_v:
            y = self.sensor_max_v
        h = self._hist_n % _HISTORY
        self._hist_t[h] = now
        self._hist_y[h] = y
        self._hist_n += 1
        status = STATUS_OK
        fault = self._take_read_fault() if self._read_faults_on else -1
        if fault != _STUCK:
            self._stuck_active = False
        if fault >= 0:
            self._faulted_reads += 1
            if fault == _READ_ERROR:
                raise HalReadError("sim: injected read error")
            if fault == _STALE:
                out.y_v = self._last_y
                out.t_ns = self._last_t_ns
                out.rx_ns = self._last_rx_ns
                out.seq = self._last_seq
                out.status = STATUS_STALE
                return
            if fault == _INVALID:
                status = STATUS_INVALID
            elif fault == _NAN:
                y = math.nan
            elif fault == _OUT_OF_RANGE:
                y = self._out_of_range_v
            elif fault == _STUCK:
                if not self._stuck_active:
                    self._stuck_active = True
                    v = self._stuck_value_v
                    self._stuck_y_v = self._last_y if v is None else v
                y = self._stuck_y_v
            else:  # _DELAY: the newest reading at least _delay_ns old
                newest = self._hist_n - 1
                limit = min(self._hist_n, _HISTORY)
                back = 1 if limit > 1 else 0
                while (back < limit - 1
                       and now - self._hist_t[(newest - back) % _HISTORY] < self._delay_ns):
                    back += 1
                j = (newest - back) % _HISTORY
                now = int(self._hist_t[j])
                y = float(self._hist_y[j])
        self._seq += 1
        out.y_v = y
        out.t_ns = now  # a delayed reading's own time: its age shows the delay
        out.rx_ns = rx_ns
        out.seq = self._seq
        out.status = status
        self._last_y = y
        self._last_t_ns = now
        self._last_rx_ns = rx_ns
        self._last_seq = self._seq

    def write(self, u_v: float) -> None:
        """Integrate to now (the old input acts until now), then command ``u_v`` (V).

        The driver saturates and rate-limits the command (module docstring).

        Raises
        ------
        HalWriteError
            Before :meth:`open`, after :meth:`close`, on a non-finite ``u_v`` or an
            injected ``"write_error"``; the command is then not applied.
        """
        if not self._open:
            raise HalWriteError("sim: write() on a device that is not open")
        now = self._now_ns()
        self._catch_up(now)
        self._writes += 1
        f = self._faults[_WRITE_ERROR]
        if f[1] != 0 and self._reads >= f[0]:
            if f[1] > 0:
                f[1] -= 1
            self._faulted_writes += 1
            raise HalWriteError("sim: injected write error")
        u = float(u_v)
        if not math.isfinite(u):
            raise HalWriteError(f"sim: non-finite command u_v={u}")
        self._u_written = u
        self._drive(u, now)

    def _drive(self, u: float, now: int) -> None:
        """The driver's answer to the command ``u`` (V) written at ``now``: saturated, then
        acting at once or ``input_delay_s`` later."""
        c = self.u_min_v if u < self.u_min_v else (self.u_max_v if u > self.u_max_v else u)
        if not self._delay_cmd_ns:
            self._apply(now, c)
            return
        if self._pend_n == _PENDING:  # the ring is full: its oldest command acts now
            self._apply(now, self._pend_u[self._pend_head])
            self._pend_head = (self._pend_head + 1) % _PENDING
            self._pend_n -= 1
        j = (self._pend_head + self._pend_n) % _PENDING
        self._pend_t[j] = now + self._delay_cmd_ns
        self._pend_u[j] = c
        self._pend_n += 1

    def _apply(self, now: int, c: float) -> None:
        """The driver starts acting on the saturated command ``c`` at ``now`` (the plant
        integrated to ``now``)."""
        ua = self._u_at(now)
        rate = dur_s = 0.0
        if self._continuous:
            du = c - ua
            if du != 0.0 and not math.isinf(self.slew_v_per_s):
                rate = self.slew_v_per_s if du > 0.0 else -self.slew_v_per_s
                dur_s = abs(du) / self.slew_v_per_s
        else:  # the per-sample limiter: a jump, clipped to slew * period, then held
            lo = ua - self._du_max_v
            hi = ua + self._du_max_v
            ua = c = lo if c < lo else (hi if c > hi else c)
        self._u_from = ua
        self._u_target = c
        self._t_cmd_ns = now
        self._commanded = self._watchdog_ns > 0  # the rig's watchdog counts from here
        self._rate = rate
        self._dur_s = dur_s

    def counters(self) -> dict[str, int]:
        """Reads, writes, faults injected, faulted reads and writes, and the plant's."""
        return {
            "reads": self._reads,
            "writes": self._writes,
            "faults_injected": self._faults_injected,
            "faulted_reads": self._faulted_reads,
            "faulted_writes": self._faulted_writes,
            "rk4_substeps": self._plant.substeps,
            "floor_contacts": self._plant.floor_contacts,
            "magnet_contact": int(self._plant.stuck),
            "watchdog_trips": self._watchdog_trips,
        }

    # ------------------------------------------------------------------ introspection
    # State at the last integration time (the last read, write or advance_to_now).
    y_true_v = property(attrgetter("_plant.y"),
                        doc="True sensor voltage in V (the model's coordinates: no noise, no"
                        " clipping, no sensor gain or offset).")

    @property
    def y_clean_v(self) -> float:
        """What the sensor reads without noise and clipping, V (``sensor_gain * y_true_v
        + sensor_offset_v``: the controller's view of the plant, for judging tracking)."""
        return self._plant.y * self.sensor_gain + self.sensor_offset_v
    ydot_true_v_per_s = property(attrgetter("_plant.v"), doc="True ``dy/dt`` in V/s.")
    touched_magnet = property(attrgetter("_plant.stuck"),
                              doc="The sphere hit the magnet (zero gap) and is stuck there.")
    on_floor = property(attrgetter("_plant.on_floor"),
                        doc="The sphere is resting on the support at ``floor_y_v``.")

    @property
    def u_applied_v(self) -> float:
        """The driver's output in V (after saturation and slew)."""
        return self._u_at(self._t_ns)

    u_command_v = property(attrgetter("_u_written"), doc="The last command written, as "
                           "written (V; the initial input before any write).")
    u_target_v = property(attrgetter("_u_target"), doc="Where the driver output is heading "
                          'in V (``"continuous-slew"``), or its held value.')

    @property
    def t_s(self) -> float:
        """Simulated time in s since the first read or write (0 before)."""
        if self._origin_ns is None:
            return 0.0
        return (self._t_ns - self._origin_ns) / 1e9
