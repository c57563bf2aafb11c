"""Gain-scheduled MPC: a bank of derived models over the travel, switched bumplessly.

The paper linearises once, at ``y_bar = 0 V``; far from it the plant's instability
``alpha = 2 gamma g / (y - y0)`` and input gain ``beta`` differ by 20 % and more
(``y = +-1.5 V``), and large steps lose the sphere. :class:`ScheduledMpc` holds one
:class:`~maglev_rt.control.mpc.MpcController` per operating point ``y_i`` (every
``spacing_v`` over the envelope, :func:`schedule_points`), each with the model derived at
``y_i`` (eq. 5, ZOH), its own equilibrium input ``u_bar(y_i)`` (eq. 4) and its own QP
solver, all built before the loop.

Which model predicts: the one nearest the **reference**, not the measured gap (why:
README, "Control it over the whole travel"); the other reading is ``by_measured``
(``controller.schedule_by = "measured"``; the two compared: docs/measurements.md).

Bumpless switching: the integral state ``z``, the current plan (the fallback's shifted
moves) and the warm start (the active set: the same rows exist in every bank member's QP)
go to the new controller; the deviations ``xi`` are formed from absolute ``y``, ``u[k-1]``
on each step, so nothing else carries state. A switch costs attribute stores, a copy of the
active set's rows and a lookup in the new controller's factor cache, unless that controller
meets the active set for the first time (then its KKT inverse is computed once, as the
solver does for any new active set). A Kalman estimator keeps the model at
``controller.y_bar_v``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from operator import attrgetter

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.mpc import MpcController, MpcSettings
from maglev_rt.control.plant import LinearModel, PlantParams, prediction_model
from maglev_rt.control.qp import QpSolver, WarmStartSolver

FloatArray = NDArray[np.float64]


def schedule_points(lo_v: float, hi_v: float, spacing_v: float) -> FloatArray:
    """Operating points ``lo, lo + s, ...`` up to ``hi`` (``hi`` itself always included).

    Returns
    -------
    (n,) sensor voltages, V, increasing; ``n >= 2`` when ``hi > lo``.
    """
    if not spacing_v > 0.0 or not hi_v >= lo_v:
        raise ValueError(f"schedule: need spacing > 0 and hi >= lo, got {spacing_v}, "
                         f"[{lo_v}, {hi_v}]")
    n = max(1, math.ceil((hi_v - lo_v) / spacing_v - 1e-9))
    return np.linspace(lo_v, hi_v, n + 1) if hi_v > lo_v else np.array([lo_v])


class ScheduledMpc:
    """A bank of MPC controllers, one per operating point, used like one
    :class:`~maglev_rt.control.mpc.MpcController` by the loop.

    Parameters
    ----------
    params : the rig's physical parameters (the models are derived from them).
    points_v : (n,) increasing operating points, V.
    period_s : sample period, s.
    settings : MPC settings shared by every member.
    make_solver : builds one QP solver per member (``None``: the closed form everywhere).
    y_bar_v : the member whose model is "the" model (telemetry, estimator), V: the
        nearest point is used.
    by_measured : pick the model nearest the measured gap instead of the reference (the
        other reading; ``controller.schedule_by = "measured"``).

    Attributes
    ----------
    members : the controllers, in the order of ``points_v``.
    active : index of the member that ran the last step.
    switches : number of switches so far.
    """

    def __init__(self, params: PlantParams, points_v: FloatArray, period_s: float,
                 settings: MpcSettings, make_solver: Callable[[], QpSolver] | None,
                 y_bar_v: float = 0.0, by_measured: bool = False) -> None:
        pts = np.asarray(points_v, dtype=np.float64)
        if pts.ndim != 1 or pts.size < 1 or np.any(np.diff(pts) <= 0.0):
            raise ValueError("ScheduledMpc: points_v must be increasing")
        self.points_v = pts
        self.models: list[LinearModel] = [prediction_model(params, float(y), period_s, "derived")
                                          for y in pts]
        self.members = [MpcController(m, settings, None if make_solver is None
                                      else make_solver()) for m in self.models]
        self.settings = settings
        self._lo = float(pts[0])
        self._n = pts.size
        self._step_v = float(pts[-1] - pts[0]) / (pts.size - 1) if pts.size > 1 else 1.0
        self._uniform = pts.size < 3 or bool(np.allclose(np.diff(pts), self._step_v))
        self.by_measured = by_measured
        self.active = self.index_for(y_bar_v)
        self.switches = 0
        self._bind(self.members[self.active])

    # ------------------------------------------------------------------ selection
    def index_for(self, r_v: float) -> int:
        """Index of the operating point nearest ``r_v`` (no allocation)."""
        if self._uniform:
            k = round((r_v - self._lo) / self._step_v) if r_v == r_v else self.active
            return 0 if k < 0 else (self._n - 1 if k >= self._n else k)
        return int(np.abs(self.points_v - r_v).argmin())  # non-uniform bank: setup only

    def _bind(self, c: MpcController) -> None:
        """Expose the active member's attributes that the loop and telemetry read."""
        self.current = c
        self.model = c.model
        self.solver = c.solver
        self.p_a, self.q_a = c.p_a, c.q_a

    def _switch(self, k: int) -> None:
        old, new = self.members[self.active], self.members[k]
        new.take_over(old)  # the integral state and the committed plan
        new.u_cmd_v, new.du_v, new.slack_v = old.u_cmd_v, old.du_v, old.slack_v
        so, sn = old.solver, new.solver
        if isinstance(so, WarmStartSolver) and isinstance(sn, WarmStartSolver):
            sn.start_from(so.active_rows())  # the same stack: the rows carry over
        self.active = k
        self.switches += 1
        self._bind(new)

    # ------------------------------------------------------------------ MpcController API
    # the active member's, read through (attrgetter: one C call, no allocation)
    du_v = property(attrgetter("current.du_v"), doc="First move of the last step, V.")
    u_cmd_v = property(attrgetter("current.u_cmd_v"), doc="``u[k-1] + du`` of the last step, V.")
    slack_v = property(attrgetter("current.slack_v"), doc="Output slack of the last step, V.")
    status = property(attrgetter("current.status"), doc="QP status of the last step.")
    plan_v = property(attrgetter("current.plan_v"), doc="(M,) the active member's plan.")
    qp = property(attrgetter("current.qp"), doc="The active member's QP data.")
    candidate_v = property(attrgetter("current.candidate_v"),
                           doc="(M,) the last step's optimal moves (committed on :meth:`commit`).")

    z = property(attrgetter("current.z"), lambda self, z: setattr(self.current, "z", z),
                 doc="The integral state (carried across switches).")

    def commit(self) -> None:
        """:meth:`MpcController.commit` of the active member."""
        self.current.commit()

    def integrate(self) -> None:
        """:meth:`MpcController.integrate` of the active member."""
        self.current.integrate()

    def take_over(self, other: MpcController | ScheduledMpc) -> None:
        """Continue where ``other`` stopped: its member (if a bank), integral state and plan
        (see :meth:`MpcController.take_over`)."""
        k = other.active if isinstance(other, ScheduledMpc) else self.active
        if k != self.active:
            self._switch(k)
        self.current.take_over(other.current if isinstance(other, ScheduledMpc) else other)

    def hold_integral(self, y_v: float, ydot_v_per_s: float, u_prev_v: float, r_v: float,
                      d_v: float = 0.0) -> None:
        """Select the member for this state and set its ``z`` so that its first move holds
        ``u_prev_v`` (see :meth:`MpcController.hold_integral`)."""
        k = self.index_for(y_v if self.by_measured else r_v)
        if k != self.active:
            self._switch(k)
        self.current.hold_integral(y_v, ydot_v_per_s, u_prev_v, r_v, d_v)

    def reset(self) -> None:
        """Forget the integral state, the plan and the warm start of every member."""
        for c in self.members:
            c.reset()

    def step(self, y_v: float, ydot_v_per_s: float, u_prev_v: float, r_v: float,
             d_v: float = 0.0) -> int:
        """Switch to the model nearest ``r_v`` (or ``y_v``, ``by_measured``) bumplessly and
        step it (see :meth:`MpcController.step`)."""
        k = self.index_for(y_v if self.by_measured else r_v)
        if k != self.active:
            self._switch(k)
        return self.current.step(y_v, ydot_v_per_s, u_prev_v, r_v, d_v)

    def fallback_du(self, u_prev_v: float) -> float:
        """The active member's fallback move (see :meth:`MpcController.fallback_du`)."""
        return self.current.fallback_du(u_prev_v)
