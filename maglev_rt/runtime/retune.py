"""Live retuning (``maglev-rt ctl set KEY=VALUE``): a new controller swapped in at a cycle.

A request runs on a control-socket thread (:meth:`Retuner.set`): the key must be one of
:data:`SETTABLE`, the changed configuration is validated like a file
(:func:`~maglev_rt.config.with_overrides`: the schema and the cross-field rules
``check-config`` runs), then the new controller and its landing backup (and, for an
estimator key, the estimator) are built there with the session's own builders, their QP
solvers given the session's time budget and, for the same QP shape, the running solver's
active set as their first warm start. The loop takes the :class:`Swap` at the start of its
next cycle (``ControlLoop.pending_swap``: one attribute read per cycle); :meth:`Swap.apply`
only moves references and floats: the plan and the integral state carry over
(:meth:`~maglev_rt.control.mpc.MpcController.take_over` with ``match_move``: the new
controller's first move in the last state equals the old one's, so there is no bump), and a
rebuilt Kalman filter continues from the old one's state. The replaced objects are kept by
the swap and dropped on the socket thread, so the control thread neither allocates, frees
nor waits for a change.

The plausibility check (``safety``) keeps the estimator noise model it started with.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

from maglev_rt.config import Config, ConfigError, with_overrides
from maglev_rt.config.rules import setpoint_range
from maglev_rt.control.estimator import KalmanEstimator
from maglev_rt.control.mpc import MpcController
from maglev_rt.control.qp import WarmStartSolver

#: The keys ``ctl set`` takes, and what a change rebuilds.
SETTABLE: dict[str, str] = {
    "controller.rho": "controller", "controller.eta": "controller",
    "controller.prediction_horizon": "controller", "controller.control_horizon": "controller",
    "controller.y_min_v": "controller", "controller.y_max_v": "controller",
    "controller.slack_weight": "controller",
    "estimator.measurement_std_v": "estimator", "estimator.process_std_v_per_s2": "estimator",
    "estimator.disturbance_std_v": "estimator",
}
_KALMAN_STATE = ("_z0", "_z1", "_z2")  # the filter's internal state (deviations)


class Swap:
    """What the loop swaps in at a cycle boundary (built off the control thread).

    Attributes
    ----------
    controller, backup : the new controllers; estimator : the new one, or ``None``.
    cfg : the configuration they were built from.
    cycle : the cycle the swap took effect at (``-1`` until the loop applied it).
    old_controller, old_backup, old_estimator : what was replaced (kept here, so that the
        control thread frees nothing; dropped with the swap on the socket thread).
    """

    __slots__ = ("_match", "backup", "cfg", "controller", "cycle", "estimator", "old_backup",
                 "old_controller", "old_estimator")

    def __init__(self, controller: Any, backup: Any, estimator: Any, cfg: Config) -> None:
        self.controller, self.backup, self.estimator = controller, backup, estimator
        self.cfg = cfg
        self.cycle = -1
        self.old_controller: Any = None
        self.old_backup: Any = None
        self.old_estimator: Any = None
        self._match = isinstance(controller, MpcController)

    def apply(self, loop: Any, cycle: int) -> None:
        """On the control thread, at the start of ``cycle``: continue the old controllers'
        plans and integral states (bumpless), the old estimator's state; swap them in."""
        c, b = self.controller, self.backup
        self.old_controller, self.old_backup = loop.controller, loop.backup
        if self._match:
            c.take_over(loop.controller, True)
            b.take_over(loop.backup, True)
        else:  # a scheduled bank: its member, integral state and plan
            c.take_over(loop.controller)
            b.take_over(loop.backup)
        loop._ctrl = b if loop._ctrl is loop.backup else c
        loop.controller, loop.backup = c, b
        e = self.estimator
        if e is not None:
            old = self.old_estimator = loop.estimator
            e.take_over(old)
            loop.estimator = e
        self.cycle = cycle


class Retuner:
    """``ctl set`` and ``ctl get`` of a running session (called on socket threads).

    Parameters
    ----------
    session : the :class:`~maglev_rt.runtime.session.Session`; its ``cfg`` is the
        configuration in force (replaced after each accepted change).
    wait_s : how long :meth:`set` waits for the loop to take a change.
    """

    def __init__(self, session: Any, wait_s: float = 1.0) -> None:
        self.session = session
        self.wait_s = wait_s
        self.since: dict[str, int] = {}  # key -> cycle of its last change
        self._lock = threading.Lock()
        # the last swap, kept until the next: what it replaced is freed here, on a socket
        # thread, never by the control thread dropping its last reference
        self._last: Swap | None = None

    def get(self, key: str) -> dict[str, Any] | str:
        """The value of ``key`` in force (any config key, or a section as a table)."""
        obj: Any = self.session.cfg
        for part in key.split("."):
            if not dataclasses.is_dataclass(obj) or part not in {
                    f.name for f in dataclasses.fields(obj)}:
                return f"unknown config key {key!r}"
            obj = getattr(obj, part)
        value = (dataclasses.asdict(obj) if dataclasses.is_dataclass(obj)
                 and not isinstance(obj, type) else obj)
        return {"key": key, "value": value, "since_cycle": self.since.get(key),
                "settable": key in SETTABLE}

    def set(self, key: str, value: Any) -> dict[str, Any] | str:
        """Validate, build, publish and wait for the swap: the reply's fields (``key``,
        ``value``, ``was``, ``cycle``) or the reason it is refused."""
        with self._lock:  # one change at a time; the control thread never takes it
            s = self.session
            swap = self.prepare(key, value)
            if isinstance(swap, str):
                return swap
            was, new_cfg = _at(s.cfg, key), swap.cfg
            s.loop.pending_swap = swap
            t_end = time.monotonic() + self.wait_s + 4 * s.cfg.loop.period_s
            while swap.cycle < 0 and time.monotonic() < t_end:
                time.sleep(min(0.001, s.cfg.loop.period_s / 4))
            if swap.cycle < 0:  # the loop has ended: nothing will take it
                s.loop.pending_swap = None
                return (f"the control loop did not take the change of {key} within "
                        f"{self.wait_s:g} s (it is not running)")
            s.cfg = new_cfg
            s.controller, s.backup = swap.controller, swap.backup
            if swap.estimator is not None:
                s.estimator = swap.estimator
            self.since[key] = swap.cycle
            self._last = swap
            return {"key": key, "value": _at(new_cfg, key), "was": was, "cycle": swap.cycle}

    def prepare(self, key: str, value: Any) -> Swap | str:
        """The :class:`Swap` for ``key = value`` (not yet published), or why it is refused."""
        from maglev_rt.runtime.session import (
            make_controllers,
            make_estimator_for,
            set_time_budget,
        )

        s = self.session
        cfg: Config = s.cfg
        if key not in SETTABLE:
            return (f"{key} is not settable while running; settable keys: "
                    + ", ".join(SETTABLE))
        if SETTABLE[key] == "estimator" and not isinstance(s.loop.estimator, KalmanEstimator):
            return (f"{key}: only the kalman estimator uses it (estimator.kind = "
                    f"\"{cfg.estimator.kind}\", which cannot change while running)")
        if s.loop.pending_swap is not None:
            return f"{key}: another change is still being swapped in; try again"
        try:
            new = with_overrides(cfg, {key: value}, "ctl set")
        except ConfigError as e:
            return "; ".join(p.describe("").lstrip(": ") for p in e.problems)
        r = s.reference.override_v
        lo, hi = setpoint_range(new)
        if r == r and not lo <= r <= hi:
            return (f"{key} = {value!r}: the setpoint in force, {r:g} V, would be outside "
                    f"the new setpoint range [{lo:g}, {hi:g}] V; move it first")
        try:
            controller, backup = make_controllers(new)
            estimator = (make_estimator_for(new, controller.model, s.device)
                         if SETTABLE[key] == "estimator" else None)
        except (ValueError, RuntimeError) as e:
            return f"{key} = {value!r}: {e}"
        set_time_budget(controller, s.monitor, new.loop.period_s)
        _warm_from(controller, s.loop.controller)
        return Swap(controller, backup, estimator, new)


def _at(cfg: Config, key: str) -> Any:
    """The value of a settable ``section.name`` key."""
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def _warm_from(new: Any, old: Any) -> None:
    """Start ``new``'s first solve from the active set ``old``'s next solve starts from,
    when both are single MPCs with the same QP rows (a hint: a set that does not certify
    is walked from, as any warm start). ``old``'s walker is only read (its C call holds
    the GIL, so the read never sees a solve half done)."""
    if not (isinstance(new, MpcController) and isinstance(old, MpcController)):
        return
    sn, so = new.solver, old.solver
    if (isinstance(sn, WarmStartSolver) and isinstance(so, WarmStartSolver)
            and new.qp.g.shape == old.qp.g.shape):
        sn.start_from(so.active_rows())

