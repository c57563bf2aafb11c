"""The fixed-rate control loop: read -> check -> estimate -> control -> limit and write ->
books, one short method per phase (:meth:`ControlLoop.cycle`).

Deadlines are absolute (``deadline += period`` on a monotonic clock, so no drift). When a
cycle overruns past the next deadline, the missed periods are counted and skipped (no
burst of catch-up cycles). The same loop runs against a :class:`~maglev_rt.runtime.clock.RealClock`
or a :class:`~maglev_rt.runtime.clock.VirtualClock` (the simulated rig then advances exactly one
period per cycle and the run goes as fast as the CPU allows), or a
:class:`~maglev_rt.runtime.clock.RigClock` (each cycle starts when its sample arrives and
its deadline is that arrival: :meth:`Clock.aligned`).

The cycle body touches only preallocated objects: no logging, no I/O but the device, no
new arrays (the row goes into the preallocated ring from one tuple, freed at once; the
supervisor appends an event object only when something happens). What one phase leaves
for the next is an argument, a return value, or an attribute set on every cycle.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from hal.base import STATUS_OK, STATUS_STALE, Device, HalError, Sample
from maglev_rt.control.capture import CaptureLaw
from maglev_rt.control.estimator import Estimator
from maglev_rt.control.mpc import MpcController
from maglev_rt.control.qp import PATH_FALLBACK, PATH_UNCONSTRAINED
from maglev_rt.control.scheduled import ScheduledMpc
from maglev_rt.runtime.actuator import ActuatorLimiter
from maglev_rt.runtime.clock import Clock
from maglev_rt.runtime.deadline import OK, REASON_NAMES, DeadlineMonitor
from maglev_rt.runtime.plausibility import MAX_GAP_PERIODS, PlausibilityMonitor
from maglev_rt.runtime.reference import Reference
from maglev_rt.runtime.rig_truth import RigMonitor
from maglev_rt.runtime.stats import CycleStats
from maglev_rt.runtime.supervisor import (
    CAPTURING,
    LANDING,
    RAMP_DOWN,
    RUNNING,
    SAFE,
    STARTING,
    Supervisor,
)

U_PREV_CHOICES = ("applied", "command")

_perf_ns = time.perf_counter_ns


class ControlLoop:
    """Everything one cycle needs, wired once.

    Parameters
    ----------
    device : the rig (already open).
    clock : real or virtual.
    estimator : speed (and disturbance) estimator.
    controller : the MPC (with its QP solver).
    backup : the closed-form controller used to land when the QP keeps failing.
    limiter : saturation and slew, applied to every write.
    supervisor : states and faults.
    monitor : deadline monitor.
    reference : the reference profile (and runtime setpoints).
    stats : the per-cycle ring.
    period_s : loop period, s.
    u_initial_v : the coil voltage held while ``starting``, V.
    u_prev_source : ``"applied"`` (the controller's ``u[k-1]`` is what was written) or
        ``"command"`` (its own last command, before the limits).
    duration_s : run this long, then stop normally (land and ramp); ``None`` = until
        stopped. Counted from the first cycle; the reference profile's time starts when the
        MPC takes over (``running``).
    prewarm : while the clock busy-waits for the deadline, run the QP's certificate once
        on the previous data (:meth:`~maglev_rt.control.qp.QpSolver.warm`) so the cycle
        does not start with caches the sleep left cold. The device's
        :meth:`~hal.base.Device.idle` runs there either way.
    plausibility : the stuck/implausible-reading tests (``None``: off).
    rig_monitor : the sample-age and rig-report checks (``None``: off).
    capture : the lift-off and capture law used in ``capturing`` (and in a landing that
        began there). ``None``: no capture law; ``capturing`` then holds the safe value
        until its time runs out (a fault), so pass one unless ``safety.start = "wait"``.
    anti_windup : conditional integration (README "Anti-windup"): the integral states
        move only in ``running``/``capturing`` cycles whose solved move was applied and
        not held by the limiter. ``False``: the MPC's ``z`` integrates on every solve.

    Degraded solves: a QP answer is applied (and committed as the plan) only when the
    deadline monitor accepts it; a late, failed, max-iteration or infeasible solve, or a
    cycle without a usable sample, applies ``fallback_du``: the last *applied* plan shifted
    by one step, clipped, then hold.
    """

    def __init__(self, device: Device, clock: Clock, estimator: Estimator,
                 controller: MpcController | ScheduledMpc,
                 backup: MpcController | ScheduledMpc, limiter: ActuatorLimiter,
                 supervisor: Supervisor, monitor: DeadlineMonitor, reference: Reference,
                 stats: CycleStats, period_s: float, u_initial_v: float,
                 u_prev_source: str = "applied", duration_s: float | None = None,
                 prewarm: bool = True,
                 plausibility: PlausibilityMonitor | None = None,
                 rig_monitor: RigMonitor | None = None, capture: CaptureLaw | None = None,
                 anti_windup: bool = True) -> None:
        if u_prev_source not in U_PREV_CHOICES:
            raise ValueError(f"u_prev_source={u_prev_source!r}: expected one of {U_PREV_CHOICES}")
        self.device = device
        self.clock = clock
        self.estimator = estimator
        self.controller = controller
        self.backup = backup
        self.limiter = limiter
        self.supervisor = supervisor
        self.monitor = monitor
        self.reference = reference
        self.stats = stats
        self.period_ns = round(period_s * 1e9)
        self.u_initial_v = u_initial_v
        self.use_applied = u_prev_source == "applied"
        self.duration_ns = None if duration_s is None else round(duration_s * 1e9)
        self.prewarm = prewarm
        self.plausibility = plausibility
        self.rig_monitor = rig_monitor
        self.capture = capture
        self.anti_windup = anti_windup
        self.period_s = period_s
        self.sample = Sample()
        self.skipped_periods = 0
        self.stop_request = ""  # set from another thread or a signal handler
        self.pending_swap: Any = None  # a live retune (runtime/retune.py), set by a socket thread
        self.cycles = 0
        self.busy = False  # inside a cycle: with ``cycles``, the watchdog's heartbeat
        self.r_v = 0.0  # last reference used
        self.safe_hold_cycles = 2
        self._skip_max = int(np.iinfo(stats.col["skipped"].dtype).max)
        # what the control phase leaves for the rest of its cycle (commit, books, row)
        self._ctrl: MpcController | ScheduledMpc = controller
        self._path = self._qp_status = -1
        self._qp_iters = self._qp_ns = 0
        self._reason = OK
        self._solved = self._applied = self._by_capture = False
        self._t_est_ns = 0  # sampling time of the last sample the estimator took

    def start(self, t0_ns: int) -> None:
        """Set the time origin (the first deadline) and the initial input."""
        self._t0_ns = t0_ns
        self._u_prev = self.limiter.u_v
        self._held = 0
        self._skipped_before = 0
        self._run_t0_ns = t0_ns  # time origin of the reference profile (start of running)
        self._backup_on = False
        self.supervisor.capture_target_v = self.reference.value(0.0)

    def run(self) -> None:
        """Run cycles until the supervisor reaches ``safe``."""
        clock = self.clock
        deadline = clock.now_ns()
        self.start(deadline)
        warm = self._warm
        # virtual time: wait for the ring's readers (telemetry, summary) instead of
        # overwriting rows they have not read; on the real clock nobody is waited for
        gate = self.stats.wait_for_readers if clock.virtual else None
        while True:
            if gate is not None:
                gate()
            clock.sleep_until(deadline, warm)
            deadline = clock.aligned(deadline)  # a rig clock: the sample's arrival
            if self.cycle(deadline):
                break
            deadline += self.period_ns
            now = clock.now_ns()
            if now > deadline:
                skipped = (now - deadline) // self.period_ns + 1
                deadline += skipped * self.period_ns
                self.skipped_periods += skipped
                self._skipped_before = skipped  # recorded in the next row, before publishing

    def _warm(self) -> None:
        """While the clock busy-waits for the deadline: the device's idle work, then (with
        ``prewarm``) the QP's certificate on the previous data."""
        self.device.idle()
        solver = self.controller.solver
        if self.prewarm and solver is not None and self.supervisor.state == RUNNING:
            solver.warm()

    def cycle(self, deadline_ns: int) -> bool:
        """One cycle for the period starting at ``deadline_ns``, in phases: requests, read,
        check, estimate, control, limit and write, commit, books, then the row; True when
        the loop should end (:meth:`run` calls it; tests may drive it directly after
        :meth:`start`)."""
        self.busy = True
        wake_ns = self.clock.now_ns()
        p0 = _perf_ns()
        sup = self.supervisor
        k = self.cycles
        swap = self.pending_swap  # a live retune, built off this thread: swapped in here
        if swap is not None:
            self.pending_swap = None
            swap.apply(self, k)
        self._requests(k, wake_ns)
        was_starting = sup.state == STARTING
        ok = self._read(wake_ns) and self._check(was_starting, wake_ns)
        p1 = _perf_ns()
        y = self._estimate(ok, was_starting, wake_ns)
        p2 = _perf_ns()
        state = sup.state
        u_req = self._control(state, ok, wake_ns)
        p3 = _perf_ns()
        u_last = self.limiter.u_v
        u_out = self._limit_and_write(u_req)
        p4 = _perf_ns()
        t_cmd_ns = self.clock.now_ns()
        self._commit(state, ok, u_req, u_out)
        self._books(state, ok, y, u_out, wake_ns, p4 - p0)
        # the row, in the order of stats.COLUMNS; the controller's move and slack only
        # when it ran; skipped saturates at the column's range (skipped_periods keeps the
        # exact count); sample_to_command_us from the sample's arrival (rx_ns; t_ns, the
        # sampling time, is earlier on a rig link) to the command written, none if stale
        xh = self.estimator.x_hat
        ctrl = self._ctrl
        path = self._path
        sk = self._skipped_before
        sample = self.sample
        self.stats.record(
            k, (wake_ns - self._t0_ns) * 1e-9, y, self.r_v, xh[1], xh[2], u_req, u_out,
            u_out - u_last, ctrl.du_v if path >= 0 else 0.0, ctrl.slack_v if path >= 0 else 0.0,
            path, self._qp_status, self._qp_iters, self._qp_ns * 1e-3,
            (wake_ns - deadline_ns) * 1e-3, (p4 - p0) * 1e-3, (p1 - p0) * 1e-3,
            (p2 - p1) * 1e-3, (p3 - p2) * 1e-3, (p4 - p3) * 1e-3, state, self._reason,
            sk if sk <= self._skip_max else self._skip_max,
            (t_cmd_ns - sample.rx_ns) * 1e-3 if sample.status != STATUS_STALE else math.nan)
        self._skipped_before = 0
        self.cycles = k + 1
        self.busy = False
        if sup.state == SAFE:
            self._held += 1
            return self._held > self.safe_hold_cycles
        return False

    def _requests(self, k: int, wake_ns: int) -> None:
        """The supervisor's tick, then a pending stop request and the end of the run."""
        sup = self.supervisor
        sup.tick(k, wake_ns)
        if self.stop_request:
            sup.request_stop(self.stop_request)
            self.stop_request = ""
        if (self.duration_ns is not None and wake_ns - self._t0_ns >= self.duration_ns
                and sup.state in (STARTING, CAPTURING, RUNNING)):
            sup.request_stop("end of run (duration reached)")

    def _read(self, wake_ns: int) -> bool:
        """Read the device into ``sample``; False when the read failed or the supervisor
        refused the sample."""
        try:
            self.device.read(self.sample)
            return self.supervisor.check_sample(self.sample, wake_ns)
        except HalError as e:
            self.supervisor.hal_error("read", e)
            return False

    def _check(self, was_starting: bool, wake_ns: int) -> bool:
        """The rig-report and plausibility checks of a fresh sample (``starting`` ..
        ``landing``); False after the fault they raise."""
        sample = self.sample
        sup = self.supervisor
        if sample.status != STATUS_OK or sup.state > LANDING:
            return True
        why = "" if self.rig_monitor is None else self.rig_monitor.check(sample, wake_ns)
        pl = self.plausibility
        # not while capturing: a sphere resting on its support legitimately reads the
        # same while the coil ramps up, far from the model's operating point
        if (not why and pl is not None and not was_starting and sup.state != CAPTURING
                and not sup.landing_capture):
            u_rig = sample.u_applied_v  # what the rig says the coil did, if it says
            why = pl.check(sample.y_v, self.limiter.u_v if u_rig != u_rig else u_rig,
                           sample.t_ns)
        if why:
            sup.fault(why, sensor_trusted=False)
            return False
        return True

    def _estimate(self, ok: bool, was_starting: bool, wake_ns: int) -> float:
        """Correct the estimate with the sample (reset it, and the controllers, when the
        run leaves ``starting``), or predict on a stale one; the reading used (NaN
        without a usable sample), V."""
        if not ok:
            return math.nan
        y = self.sample.y_v
        sup = self.supervisor
        if was_starting and sup.state != STARTING:  # running, or capturing from rest
            self._t_est_ns = self.sample.t_ns
            self.estimator.reset(y, self._u_prev)
            if self.plausibility is not None:
                self.plausibility.reset(y, self._u_prev)
            self.controller.reset()
            self.backup.reset()
            self.r_v = y
            self._run_t0_ns = wake_ns
            if sup.state == CAPTURING and self.capture is not None:
                self.capture.reset(y)
        elif self.sample.status == STATUS_OK:
            # periods since the last sample the estimate took (skipped or late cycles): the
            # model predicts across them, at most MAX_GAP_PERIODS (the plausibility test's),
            # so a model-based estimate keeps its time base
            t = self.sample.t_ns
            gap = min((t - self._t_est_ns + self.period_ns // 2) // self.period_ns,
                      MAX_GAP_PERIODS)
            while gap > 1:
                self.estimator.predict(self.limiter.u_v)
                gap -= 1
            self._t_est_ns = t
            self.estimator.update(y, self.limiter.u_v)
        else:  # stale but within the timeout: no new measurement to correct with
            self.estimator.predict(self.limiter.u_v)
            self._t_est_ns += self.period_ns
        return y

    def _control(self, state: int, ok: bool, wake_ns: int) -> float:
        """The input asked for in ``state``, V: the capture law's, the MPC's (or its
        fallback), the initial value while ``starting``, the safe value after. The
        solve's books (path, status, iterations, time, deadline reason) go to the row."""
        self._path = -1
        self._qp_status = -1
        self._qp_iters = 0
        self._qp_ns = 0
        self._reason = OK
        self._solved = False  # an MPC step ran this cycle
        self._applied = False  # ... and its answer is what is applied
        sup = self.supervisor
        self._by_capture = self.capture is not None and (
            state == CAPTURING or (state == LANDING and sup.landing_capture))
        if self._by_capture:
            return self._capture_step(state, ok)
        if state in (RUNNING, LANDING):
            return self._mpc_step(state, ok, wake_ns)
        if state == STARTING:
            return self.u_initial_v
        return sup.limits.safe_u_v  # ramp_down, safe

    def _capture_step(self, state: int, ok: bool) -> float:
        """The capture law's input (held without a usable sample), V."""
        capture = self.capture
        assert capture is not None
        sup = self.supervisor
        if state == CAPTURING:
            r = sup.capture_reference(self.r_v)
        else:
            r = sup.landing_reference(self.r_v)
        self.r_v = r
        if not ok:
            return self.limiter.u_v  # no usable sample: hold
        xh = self.estimator.x_hat
        return capture.step(float(xh[0]), float(xh[1]), r, sup.ref_rate_v_per_s)

    def _mpc_step(self, state: int, ok: bool, wake_ns: int) -> float:
        """The MPC's input (the backup's in a landing that needs it), V: its solve when the
        deadline monitor accepts it, else its fallback (the last applied plan, shifted)."""
        sup = self.supervisor
        if state == RUNNING:
            r = self.reference.value((wake_ns - self._run_t0_ns) * 1e-9)
        else:
            r = sup.landing_reference(self.r_v)
        self.r_v = r
        ctrl = self.controller
        if sup.landing_backup and state == LANDING:
            if not self._backup_on:  # bumpless: the backup continues the main's plan
                self.backup.take_over(ctrl)  # and integral state
                self._backup_on = True
            ctrl = self.backup
        self._ctrl = ctrl
        u_prev = self._u_prev
        if not ok:
            ctrl.fallback_du(u_prev)
            self._path = PATH_FALLBACK
            return ctrl.u_cmd_v
        xh = self.estimator.x_hat
        status = ctrl.step(float(xh[0]), float(xh[1]), u_prev, r, float(xh[2]))
        self._qp_status = status
        self._solved = True
        self._applied = True
        solver = ctrl.solver
        if solver is None:
            self._path = PATH_UNCONSTRAINED
            return ctrl.u_cmd_v
        self._qp_iters = solver.iterations
        self._qp_ns = qp_ns = solver.solve_ns
        self._reason = reason = self.monitor.judge_qp(status, qp_ns)
        if reason == OK:
            self._path = solver.path
        else:
            self._applied = False
            ctrl.fallback_du(u_prev)
            self._path = PATH_FALLBACK
        return ctrl.u_cmd_v

    def _limit_and_write(self, u_req: float) -> float:
        """Saturate and slew-limit ``u_req``, write it; the value written, V."""
        u_out = self.limiter.limit(u_req)
        try:
            self.device.write(u_out)
            if self.rig_monitor is not None:
                self.rig_monitor.wrote(u_out)
        except HalError as e:
            self.supervisor.hal_error("write", e)
        return u_out

    def _commit(self, state: int, ok: bool, u_req: float, u_out: float) -> None:
        """The next solve's ``u[k-1]``; the applied answer becomes the plan; the integral
        states move by the anti-windup rule."""
        self._u_prev = u_out if self.use_applied else u_req
        ctrl = self._ctrl
        if self._applied:
            ctrl.commit()
        free = not self.limiter.held
        if self._solved and (not self.anti_windup or (self._applied and free
                                                      and state == RUNNING)):
            ctrl.integrate()
        if self._by_capture and ok and free and state == CAPTURING:
            assert self.capture is not None
            self.capture.integrate()

    def _books(self, state: int, ok: bool, y: float, u_out: float, wake_ns: int,
               compute_ns: int) -> None:
        """The supervisor's end-of-cycle checks: the deadline streak while ``running``,
        the landing, the capture's hand-over, the ramp."""
        sup = self.supervisor
        if state == RUNNING and self.monitor.end_cycle(self._reason, compute_ns):
            sup.fault(f"deadline: {self.monitor.streak} consecutive QP misses/failures "
                      f"(last: {REASON_NAMES[self._reason]})", sensor_trusted=True)
        if state == LANDING and ok:
            sup.check_landing(y, self.r_v, wake_ns)
        elif state == CAPTURING and ok:
            if sup.check_capture(y, self.r_v, wake_ns):
                self._hand_over(y, u_out, wake_ns)
        elif state == RAMP_DOWN:
            sup.check_ramp(u_out)

    def _hand_over(self, y: float, u_out: float, wake_ns: int) -> None:
        """Captured: the MPC starts from here, holding the capture law's input (bumpless)."""
        xh = self.estimator.x_hat
        self.controller.reset()
        self.backup.reset()
        self.controller.hold_integral(float(xh[0]), float(xh[1]), u_out, self.r_v,
                                      float(xh[2]))
        self.backup.take_over(self.controller)
        if self.plausibility is not None:  # its tests start with the MPC
            self.plausibility.reset(y, u_out)
        self._run_t0_ns = wake_ns + self.period_ns
