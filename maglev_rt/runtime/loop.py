"""The fixed-rate control loop: read -> estimate -> control -> limits -> write.

Deadlines are absolute (``deadline += period`` on a monotonic clock, so no drift). When a
cycle overruns past the next deadline, the missed periods are counted and skipped (no
burst of catch-up cycles). The same loop runs against a :class:`~maglev_rt.runtime.clock.RealClock`
or a :class:`~maglev_rt.runtime.clock.VirtualClock` (the simulated rig then advances exactly one
period per cycle and the run goes as fast as the CPU allows), or a
:class:`~maglev_rt.runtime.clock.RigClock` (each cycle starts when its sample arrives and
its deadline is that arrival: :meth:`Clock.aligned`).

The cycle body touches only preallocated objects: no logging, no I/O but the device, no
new arrays (the supervisor appends an event object only when something happens).
"""

from __future__ import annotations

import math
import time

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
from maglev_rt.runtime.plausibility import PlausibilityMonitor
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
        self.cycles = 0
        self.r_v = 0.0  # last reference used
        self.safe_hold_cycles = 2
        c = stats.col
        self._c = (c["cycle"], c["t_s"], c["y_v"], c["r_v"], c["ydot_v_per_s"], c["d_v"],
                   c["u_cmd_v"], c["u_v"], c["du_v"], c["du_cmd_v"], c["slack_v"], c["qp_path"],
                   c["qp_status"], c["qp_iters"], c["qp_us"], c["lateness_us"],
                   c["compute_us"], c["read_us"], c["estimate_us"], c["control_us"],
                   c["write_us"], c["state"], c["miss"], c["skipped"],
                   c["sample_to_command_us"])
        self._skip_max = int(np.iinfo(stats.col["skipped"].dtype).max)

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
        """One cycle for the period starting at ``deadline_ns``; True when the loop should
        end (:meth:`run` calls it; tests may drive it directly after :meth:`start`)."""
        wake_ns = self.clock.now_ns()
        p0 = _perf_ns()
        sup = self.supervisor
        k = self.cycles
        sup.tick(k, wake_ns)
        if self.stop_request:
            sup.request_stop(self.stop_request)
            self.stop_request = ""
        if (self.duration_ns is not None and wake_ns - self._t0_ns >= self.duration_ns
                and sup.state in (STARTING, CAPTURING, RUNNING)):
            sup.request_stop("end of run (duration reached)")

        # read
        sample = self.sample
        was_starting = sup.state == STARTING
        try:
            self.device.read(sample)
            ok = sup.check_sample(sample, wake_ns)
        except HalError as e:
            sup.hal_error("read", e)
            ok = False
        if ok and sample.status == STATUS_OK and sup.state <= LANDING:  # starting..landing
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
                ok = False
        p1 = _perf_ns()

        # estimate
        est = self.estimator
        y = sample.y_v if ok else math.nan
        if ok:
            if was_starting and sup.state != STARTING:  # running, or capturing from rest
                est.reset(y, self._u_prev)
                if self.plausibility is not None:
                    self.plausibility.reset(y, self._u_prev)
                self.controller.reset()
                self.backup.reset()
                self.r_v = y
                self._run_t0_ns = wake_ns
                if sup.state == CAPTURING and self.capture is not None:
                    self.capture.reset(y)
            elif sample.status == STATUS_OK:
                est.update(y, self.limiter.u_v)
            else:  # stale but within the timeout: no new measurement to correct with
                est.predict(self.limiter.u_v)
        p2 = _perf_ns()

        # control
        state = sup.state
        ctrl = self.controller
        path = -1
        qp_status = -1
        qp_iters = 0
        qp_ns = 0
        reason = OK
        u_prev = self._u_prev
        xh = est.x_hat
        solved = False  # an MPC step ran this cycle
        applied = False  # ... and its answer is what is applied
        capture = self.capture
        by_capture = capture is not None and (
            state == CAPTURING or (state == LANDING and sup.landing_capture))
        if by_capture:
            assert capture is not None
            r_last = self.r_v
            if state == CAPTURING:
                r = sup.capture_reference(r_last)
            else:
                r = sup.landing_reference(r_last)
            self.r_v = r
            if ok:
                u_req = capture.step(float(xh[0]), float(xh[1]), r, sup.ref_rate_v_per_s)
            else:
                u_req = self.limiter.u_v  # no usable sample: hold
        elif state in (RUNNING, LANDING):
            if state == RUNNING:
                r = self.reference.value((wake_ns - self._run_t0_ns) * 1e-9)
            else:
                r = sup.landing_reference(self.r_v)
            self.r_v = r
            if sup.landing_backup and state == LANDING:
                if not self._backup_on:  # bumpless: the backup continues the main's plan
                    self.backup.take_over(ctrl)  # and integral state
                    self._backup_on = True
                ctrl = self.backup
            if ok:
                qp_status = ctrl.step(float(xh[0]), float(xh[1]), u_prev, r, float(xh[2]))
                solved = True
                applied = True
                solver = ctrl.solver
                if solver is None:
                    path = PATH_UNCONSTRAINED
                else:
                    path = solver.path
                    qp_iters = solver.iterations
                    qp_ns = solver.solve_ns
                    reason = self.monitor.judge_qp(qp_status, qp_ns)
                    if reason != OK:
                        applied = False
                        ctrl.fallback_du(u_prev)
                        path = PATH_FALLBACK
            else:
                ctrl.fallback_du(u_prev)
                path = PATH_FALLBACK
            u_req = ctrl.u_cmd_v
        elif state == STARTING:
            u_req = self.u_initial_v
            r = self.r_v
        else:  # ramp_down, safe
            u_req = sup.limits.safe_u_v
            r = self.r_v
        p3 = _perf_ns()

        # limits and write
        u_last = self.limiter.u_v
        u_out = self.limiter.limit(u_req)
        try:
            self.device.write(u_out)
            if self.rig_monitor is not None:
                self.rig_monitor.wrote(u_out)
        except HalError as e:
            sup.hal_error("write", e)
        p4 = _perf_ns()
        t_cmd_ns = self.clock.now_ns()
        self._u_prev = u_out if self.use_applied else u_req
        # the applied answer becomes the plan; integral states by the anti-windup rule
        if applied:
            ctrl.commit()
        free = not self.limiter.held
        if solved and (not self.anti_windup or (applied and free and state == RUNNING)):
            ctrl.integrate()
        if by_capture and ok and free and state == CAPTURING:
            assert capture is not None
            capture.integrate()

        # books
        if state == RUNNING and self.monitor.end_cycle(reason, p4 - p0):
            sup.fault(f"deadline: {self.monitor.streak} consecutive QP misses/failures "
                      f"(last: {REASON_NAMES[reason]})", sensor_trusted=True)
        if state == LANDING and ok:
            sup.check_landing(y, r, wake_ns)
        elif state == CAPTURING and ok:
            if sup.check_capture(y, r, wake_ns):  # hand-over: the MPC starts from here,
                self.controller.reset()  # holding the capture law's input (bumpless)
                self.backup.reset()
                self.controller.hold_integral(float(xh[0]), float(xh[1]), u_out, r,
                                              float(xh[2]))
                self.backup.take_over(self.controller)
                if self.plausibility is not None:  # its tests start with the MPC
                    self.plausibility.reset(y, u_out)
                self._run_t0_ns = wake_ns + self.period_ns
        elif state == RAMP_DOWN:
            sup.check_ramp(u_out)
        st = self.stats
        i = st.count % st.capacity
        (c_cycle, c_t, c_y, c_r, c_yd, c_d, c_ucmd, c_u, c_du, c_ducmd, c_slack, c_path, c_status,
         c_iters, c_qp, c_late, c_comp, c_read, c_est, c_ctrl, c_write, c_state, c_miss,
         c_skip, c_s2c) = self._c
        c_cycle[i] = k
        c_t[i] = (wake_ns - self._t0_ns) * 1e-9
        c_y[i] = y
        c_r[i] = r
        c_yd[i] = xh[1]
        c_d[i] = xh[2]
        c_ucmd[i] = u_req
        c_u[i] = u_out
        c_du[i] = u_out - u_last
        c_ducmd[i] = ctrl.du_v if path >= 0 else 0.0
        c_slack[i] = ctrl.slack_v if path >= 0 else 0.0
        c_path[i] = path
        c_status[i] = qp_status
        c_iters[i] = qp_iters
        c_qp[i] = qp_ns * 1e-3
        c_late[i] = (wake_ns - deadline_ns) * 1e-3
        c_comp[i] = (p4 - p0) * 1e-3
        c_read[i] = (p1 - p0) * 1e-3
        c_est[i] = (p2 - p1) * 1e-3
        c_ctrl[i] = (p3 - p2) * 1e-3
        c_write[i] = (p4 - p3) * 1e-3
        c_state[i] = state
        c_miss[i] = reason
        # the row's field saturates (int16: a stall of 164 s at 200 Hz); skipped_periods
        # keeps the exact count
        sk = self._skipped_before
        c_skip[i] = sk if sk <= self._skip_max else self._skip_max
        # from the sample's arrival (rx_ns; t_ns, the sampling time, is earlier on a rig
        # link) to the command written; none if stale
        c_s2c[i] = ((t_cmd_ns - sample.rx_ns) * 1e-3 if sample.status != STATUS_STALE
                    else math.nan)
        self._skipped_before = 0
        st.count += 1
        self.cycles = k + 1
        if sup.state == SAFE:
            self._held += 1
            return self._held > self.safe_hold_cycles
        return False
