"""Wiring: config -> device, estimator, controller, supervisor, loop; the run summary.

:func:`build_session` does everything that happens once (parse nothing: it takes a typed
:class:`~maglev_rt.config.Config`), :func:`Session.run` runs the loop to the safe state,
and :func:`summarise` turns the statistics into the ``--stats-json`` summary. The CLI, the
paper reproduction and the tests all go through here, so what is tested is what runs.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

from hal.base import Device, HalError, Sample
from maglev_rt.config import Config
from maglev_rt.config.rules import resolved_clock_source
from maglev_rt.control.capture import CaptureLaw
from maglev_rt.control.estimator import Estimator, OracleEstimator, make_estimator
from maglev_rt.control.mpc import MpcController, MpcSettings
from maglev_rt.control.plant import LinearModel, prediction_model
from maglev_rt.control.qp import PATH_FALLBACK, PATH_NAMES, QpSolver, make_solver
from maglev_rt.control.scheduled import ScheduledMpc, schedule_points
from maglev_rt.runtime.actuator import ActuatorLimiter
from maglev_rt.runtime.clock import Clock, RealClock, RigClock, VirtualClock
from maglev_rt.runtime.deadline import COMPUTE_OVERRUN, REASON_NAMES, DeadlineMonitor
from maglev_rt.runtime.loop import ControlLoop
from maglev_rt.runtime.plausibility import PlausibilityMonitor
from maglev_rt.runtime.reference import Reference, make_reference
from maglev_rt.runtime.rig_truth import RigMonitor
from maglev_rt.runtime.stats import MAX_WINDOW_ROWS, CycleStats, RunSummary
from maglev_rt.runtime.supervisor import RUNNING, STATE_NAMES, Supervisor
from maglev_rt.runtime.watchdog import Watchdog

#: Exit codes of ``maglev-rt run`` (documented in the README).
EXIT_OK = 0
EXIT_USAGE = 2
EXIT_DEVICE = 3
EXIT_FAULT = 4

#: What the loop steps: one MPC, or a scheduled bank of them.
Controller = MpcController | ScheduledMpc

class DeviceStartError(RuntimeError):
    """The device could not be created or opened (exit code 3)."""


def mpc_settings(cfg: Config, period_s: float) -> MpcSettings:
    """The controller's settings: the ``[controller]`` keys of the same names, and the rig's
    limits where ``rate_constraint`` and ``input_constraint`` put them into the QP."""
    c, rig = cfg.controller, cfg.rig
    same = {f.name: getattr(c, f.name) for f in dataclasses.fields(MpcSettings)
            if hasattr(c, f.name)}
    return MpcSettings(**same, du_max_v=rig.slew_v_per_s * period_s if c.rate_constraint
                       else None, u_min_v=rig.u_min_v if c.input_constraint else None,
                       u_max_v=rig.u_max_v if c.input_constraint else None)


def make_controllers(cfg: Config, solver: QpSolver | None = None
                     ) -> tuple[Controller, Controller]:
    """The controller (with its QP solver) and the closed-form backup used for landing.

    ``solver`` replaces the configured solver (tests; a fixed model only).
    """
    period_s = cfg.loop.period_s
    c = cfg.controller
    params = cfg.rig.plant_params()
    settings = mpc_settings(cfg, period_s)

    def new_solver() -> QpSolver:
        return make_solver(c.solver, c.warm_start, c.qp_max_iter)

    if c.model == "scheduled":  # the safety envelope within the output limits
        pts = schedule_points(max(c.y_min_v, cfg.safety.y_min_v),
                              min(c.y_max_v, cfg.safety.y_max_v), c.schedule_spacing_v)
        by_y = c.schedule_by == "measured"
        return (ScheduledMpc(params, pts, period_s, settings, new_solver, c.y_bar_v, by_y),
                ScheduledMpc(params, pts, period_s, settings, None, c.y_bar_v, by_y))
    model = prediction_model(params, c.y_bar_v, period_s, c.model)
    return (MpcController(model, settings, solver if solver is not None else new_solver()),
            MpcController(model, settings, None))


def qp_solvers(controller: Controller) -> list[QpSolver]:
    """Every QP solver of ``controller`` (one per member of a scheduled bank)."""
    members = controller.members if isinstance(controller, ScheduledMpc) else [controller]
    return [m.solver for m in members if m.solver is not None]


def set_time_budget(controller: Controller, monitor: DeadlineMonitor, period_s: float) -> None:
    """A solve stops at the period when the monitor enforces time (virtual time: no budget)."""
    if monitor.enforce_time:
        for s in qp_solvers(controller):
            s.time_budget_ns = round(period_s * 1e9)


def device_options(cfg: Config) -> dict[str, Any]:
    """The configured backend's keyword arguments: its ``[hal.<backend>]`` section as it is
    (the constructors' keywords are the sections' keys); the simulated rig also takes the
    rig's physics and limits and the loop period, the DAQ card the safe value."""
    rig = cfg.rig
    options = dataclasses.asdict(getattr(cfg.hal, cfg.hal.backend))
    if cfg.hal.backend == "sim":
        options.update(params=rig.plant_params(), period_s=cfg.loop.period_s,
                       u_min_v=rig.u_min_v, u_max_v=rig.u_max_v, slew_v_per_s=rig.slew_v_per_s)
    elif cfg.hal.backend == "daq":  # the value its dead-man writes
        options.update(safe_u_v=cfg.safety.safe_u_v)
    return options


def make_device(cfg: Config, clock: Clock) -> Device:
    """Create (not open) the configured backend; imports it only now."""
    from hal.registry import load_backend

    cls: Any = load_backend(cfg.hal.backend)  # its keywords are the section's keys
    return cls(**device_options(cfg), now_ns=clock.now_ns)


def _rig_clock(cfg: Config, device: Device, base: Clock) -> Clock:
    """The rig-synchronous clock over an open serial or CAN ``device``.

    The wait for the sample moves from the read (``read_timeout_s``) to the clock: the
    read then only drains (``read_timeout_s = 0``), and the clock waits for a missing
    sample up to the section's ``read_timeout_s`` past the due time.
    """
    if not isinstance(base, RealClock) or not hasattr(device, "wait_sample"):
        device.close()
        raise ValueError(f"loop.clock_source = \"rig\" needs a rig that sends samples "
                         f"(serial or CAN); {type(device).__name__} cannot pace the loop")
    grace_s = getattr(cfg.hal, cfg.hal.backend).read_timeout_s
    dev: Any = device
    dev.read_timeout_s = 0.0
    return RigClock(dev, base, cfg.loop.rig_lead_s, grace_s, cfg.loop.period_s)


def make_estimator_for(cfg: Config, model: LinearModel, device: Device) -> Estimator:
    """The configured estimator (``oracle`` reads the simulated rig's true state)."""
    if cfg.estimator.kind == "oracle":
        if not hasattr(device, "ydot_true_v_per_s"):
            raise ValueError("estimator.kind = \"oracle\" needs the simulated rig")
        return OracleEstimator(device, model.period_s)  # type: ignore[arg-type]
    return make_estimator(model=model, **dataclasses.asdict(cfg.estimator))


def _rig_input_now(device: Device, default_v: float, wait_s: float = 0.5) -> float:
    """The coil input the rig applies now, so the loop starts from it without a jump.

    Backends that report it (``u_applied_v``: the simulated rig, and serial/CAN rigs once
    their first sample arrived) are polled for up to ``wait_s`` (setup, not real time);
    otherwise ``default_v`` (the safe value) is assumed.
    """
    if not hasattr(device, "u_applied_v"):
        return default_v
    probe = Sample()
    t_end = time.monotonic() + wait_s
    while True:
        u = float(getattr(device, "u_applied_v"))  # noqa: B009 - not part of Device
        if math.isfinite(u) or time.monotonic() > t_end:
            break
        try:
            device.read(probe)
        except HalError:
            break
        time.sleep(0.001)
    return u if math.isfinite(u) else default_v


@dataclasses.dataclass
class Session:
    """One wired daemon: everything built, the device open, ready to :meth:`run`."""

    cfg: Config
    clock: Clock
    device: Device
    model: LinearModel
    controller: Controller
    backup: Controller
    estimator: Estimator
    supervisor: Supervisor
    monitor: DeadlineMonitor
    reference: Reference
    stats: CycleStats
    loop: ControlLoop
    summary: RunSummary
    wall_s: float = 0.0
    opened: bool = False

    def open(self) -> None:
        """Open the device and start from the coil input the rig applies now (done by
        :func:`build_session` unless ``open_device=False``; :meth:`run` does it if needed).

        Raises
        ------
        DeviceStartError : the device could not be opened.
        """
        if self.opened:
            return
        try:
            self.device.open()
        except (HalError, OSError) as e:
            raise DeviceStartError(
                f"could not open the {self.cfg.hal.backend!r} device: {e}") from e
        self.opened = True
        try:
            u_initial = _rig_input_now(self.device, self.cfg.safety.safe_u_v)
        except BaseException:
            self.device.close()  # opened but never written: close it before giving up
            self.opened = False
            raise
        self.loop.limiter.u_v = min(max(u_initial, self.cfg.rig.u_min_v), self.cfg.rig.u_max_v)
        self.loop.u_initial_v = u_initial

    def run(self, on_stuck: Callable[[str], None] | None = None) -> None:
        """Run to the safe state; the device is closed afterwards, whatever happens.

        A stuck cycle (:mod:`~maglev_rt.runtime.watchdog`) never returns here: the
        watchdog makes the coil safe, then calls ``on_stuck(reason)`` on its thread (the
        summary is complete), which must end the process; by default it prints the
        reason and exits with :data:`EXIT_FAULT`.
        """
        self.open()
        t0 = time.perf_counter()

        def stuck(reason: str) -> None:
            self.wall_s = time.perf_counter() - t0
            self.summary.stop()
            if on_stuck is not None:
                on_stuck(reason)
            print(f"maglev-rt: error: {reason}", file=sys.stderr, flush=True)
            os._exit(EXIT_FAULT)

        dog = Watchdog(self.loop, self.cfg.safety.safe_u_v, stuck).start()
        self.summary.start()
        try:
            self.loop.run()
        finally:
            dog.stop()
            self.wall_s = time.perf_counter() - t0
            self.device.close()
            self.summary.stop()

    @property
    def deadline_misses(self) -> int:
        """Cycles over their compute budget plus skipped periods (summary, status line)."""
        return int(self.loop.skipped_periods + self.monitor.counts[COMPUTE_OVERRUN])

    @property
    def exit_code(self) -> int:
        """0 after a normal stop, 4 after a fault, 3 when the rig never answered."""
        if self.supervisor.no_answer:
            return EXIT_DEVICE
        return EXIT_FAULT if self.supervisor.fault_reason else EXIT_OK


def build_session(cfg: Config, clock: str = "virtual", duration_s: float | None = None,
                  solver: QpSolver | None = None, device: Device | None = None,
                  stats_capacity: int | None = None,
                  enforce_deadlines: bool | None = None,
                  open_device: bool = True) -> Session:
    """Build and open everything the configuration describes.

    Parameters
    ----------
    cfg : the validated configuration.
    clock : ``"real"`` or ``"virtual"`` (virtual needs the simulated rig).
    duration_s : stop normally after this long (``None``: until stopped).
    solver : a QP solver to use instead of the configured one (tests: test doubles).
    device : a device to use instead of the configured backend (tests).
    stats_capacity : rows of the statistics ring (default: the whole run if it is bounded
        and fits :data:`~maglev_rt.runtime.stats.MAX_WINDOW_ROWS`, else that rolling window;
        the summary is folded as the run goes).
    enforce_deadlines : compare QP and cycle times with their budgets (default: with the
        real clock only; in virtual time budgets would make runs non-deterministic).
    open_device : open the device now (default); ``False`` leaves it to
        :meth:`Session.open` or :meth:`Session.run` (the daemon starts its telemetry
        first, so that a simulated rig, whose physics start at ``open``, is not left
        uncontrolled meanwhile).

    Raises
    ------
    ValueError : a usage error (virtual clock with real hardware, ...).
    DeviceStartError : the device could not be created or opened.
    """
    period_s = cfg.loop.period_s
    if clock == "virtual":
        if cfg.hal.backend != "sim" and device is None:
            raise ValueError("--clock virtual needs the simulated rig (hal.backend = \"sim\"); "
                             f"the configured backend is {cfg.hal.backend!r}")
        clk: Clock = VirtualClock()
    elif clock == "real":
        clk = RealClock(cfg.loop.wake, cfg.loop.spin_s, cfg.loop.sleep_slice_s)
    else:
        raise ValueError(f"clock {clock!r}: expected \"real\" or \"virtual\"")
    controller, backup = make_controllers(cfg, solver)
    model = controller.model
    if device is None:
        try:
            device = make_device(cfg, clk)
        except HalError as e:
            raise DeviceStartError(f"backend {cfg.hal.backend!r}: {e}") from e
    if not clk.virtual and resolved_clock_source(cfg) == "rig":
        clk = _rig_clock(cfg, device, clk)  # not yet open: it only keeps the device
    estimator = make_estimator_for(cfg, model, device)
    u_initial = cfg.safety.safe_u_v  # until Session.open() asks the rig
    limiter = ActuatorLimiter(cfg.rig, period_s, u_initial)
    supervisor = Supervisor(cfg.safety, period_s)
    monitor = DeadlineMonitor(cfg.deadline, period_s, (not clk.virtual)
                              if enforce_deadlines is None else enforce_deadlines)
    set_time_budget(controller, monitor, period_s)
    reference = make_reference(cfg.reference, period_s)
    if stats_capacity is None:
        stats_capacity = (MAX_WINDOW_ROWS if duration_s is None
                          else min(int(duration_s / period_s) + 2000, MAX_WINDOW_ROWS))
    stats = CycleStats(stats_capacity)
    summary = RunSummary(stats, max(PATH_NAMES) + 1, len(REASON_NAMES), RUNNING, PATH_FALLBACK)
    capture = CaptureLaw(cfg.rig.plant_params(), period_s,
                         cfg.safety.capture_bandwidth_rad_per_s)
    loop = ControlLoop(device, clk, estimator, controller, backup, limiter, supervisor, monitor,
                       reference, stats, period_s, u_initial,
                       u_prev_source=cfg.controller.u_prev_source, duration_s=duration_s,
                       prewarm=cfg.loop.prewarm,
                       plausibility=PlausibilityMonitor(model, cfg.safety, cfg.estimator),
                       rig_monitor=RigMonitor(cfg.safety, period_s, cfg.rig.slew_v_per_s),
                       capture=capture, anti_windup=cfg.controller.anti_windup)
    session = Session(cfg, clk, device, model, controller, backup, estimator, supervisor,
                      monitor, reference, stats, loop, summary)
    if open_device:
        session.open()
    return session


def summarise(s: Session) -> dict[str, Any]:
    """The run summary (``--stats-json``; key names are part of the interface).

    Counts and the tracking error cover every cycle of the run (folded as it went, see
    :class:`~maglev_rt.runtime.stats.RunSummary`); percentiles are exact while the whole
    run fits the statistics ring, streaming (within 0.25 %) beyond it.
    """
    st, acc = s.stats, s.summary
    acc.fold()
    fallbacks = {REASON_NAMES[i]: int(acc.fallbacks[i]) for i in range(1, len(REASON_NAMES))}
    fallbacks["bad_sample"] = int(acc.fallbacks[0])
    ev = s.supervisor.events
    return {
        "cycles": int(st.count),
        "period_s": s.cfg.loop.period_s,
        "duration_s": st.count * s.cfg.loop.period_s if s.clock.virtual else s.wall_s,
        "deadline_misses": s.deadline_misses,
        "skipped_periods": int(s.loop.skipped_periods),
        "fallbacks": fallbacks,
        "lateness_us": acc.percentiles("lateness_us"),
        "cycle_us": acc.percentiles("compute_us"),
        "qp_us": acc.percentiles("qp_us"),
        "qp_paths": {name: int(acc.paths[k]) for k, name in PATH_NAMES.items()},
        "qp_kernel": next((k for q in qp_solvers(s.controller)
                           if (k := getattr(q, "kernel_name", ""))), None),
        "sim_kernel": getattr(s.device, "kernel_name", None),  # the simulated rig's plant
        # who sleeps the loop's wait slices ("c" or "python"; None in virtual time)
        "wait_kernel": getattr(getattr(s.clock, "base", s.clock), "wait_kernel_name", None),
        # the wait the loop ran with (maglev-rt tune-host chooses it on a host)
        "wait": {k: getattr(s.cfg.loop, k) for k in ("wake", "spin_s", "sleep_slice_s",
                                                      "cpu_dma_latency_us")},
        "faults": [s.supervisor.fault_reason] if s.supervisor.fault_reason else [],
        "final_state": STATE_NAMES[s.supervisor.state],
        "stop_reason": s.supervisor.stop_reason,
        "rms_tracking_error_v": (float(math.sqrt(acc.err_sq / acc.err_n)) if acc.err_n
                                 else None),
        "events": [f"{e.t_s:.3f}s {e.state_from}->{e.state_to}: {e.reason}" for e in ev],
        "events_dropped": ev.dropped,
        "summary_lost_rows": acc.lost_rows,
        "clock": "virtual" if s.clock.virtual else "real",
        "clock_source": "rig" if isinstance(s.clock, RigClock) else "host",
        "sample_to_command_us": acc.percentiles("sample_to_command_us"),
        "wall_s": s.wall_s,
        "device": s.device.counters(),
        **({"rig_clock": {"synced_cycles": s.clock.synced, "missed_samples": s.clock.missed,
                          "relocks": s.clock.relocks}}
           if isinstance(s.clock, RigClock) else {}),
        "sample_age_max_ms": (None if s.loop.rig_monitor is None
                              else s.loop.rig_monitor.max_age_ns * 1e-6),
    }
