"""The QP solvers side by side: a recorded QP sequence, interleaved replays, scaling.

Every solver is a :class:`~maglev_rt.control.qp.QpSolver` (:mod:`tools.bench_adapters`), so the
same object replays a recorded sequence (:func:`replay`) and plugs into
:class:`~maglev_rt.control.mpc.MpcController` for the scaling study (:func:`scaling_point`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.config import Config, with_overrides
from maglev_rt.control.mpc import MpcController
from maglev_rt.control.qp import SOLVED, DaqpSolver, QpData, WarmStartSolver
from maglev_rt.runtime.session import build_session
from tools.bench_adapters import CvxpyParam, DaqpDirect, make
from tools.bench_exact import ExactReference, max_violation
from tools.qp_sequence import PROFILE, QpRecord, Recorder, fresh, load, run_overrides

FloatArray = NDArray[np.float64]

# -------------------------------------------------------------------- replay
@dataclass
class Replay:
    """One solver's replay of a sequence over all rounds."""

    times_us: list[FloatArray] = field(default_factory=list)  # per round
    iters: NDArray[np.int64] | None = None
    xs: FloatArray | None = None  # answers of the first round
    status: NDArray[np.int64] | None = None
    paths: NDArray[np.int64] | None = None  # qp.PATH_* of the first round
    note: str = ""


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null (OSQP's C code prints "Polishing not needed")."""
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def replay(names: Sequence[str], data: QpData, log: Sequence[QpRecord], rounds: int,
           progress: Callable[[str], None] = lambda s: None,
           max_iter: int = 30, warm_passes: int = 0) -> dict[str, Replay]:
    """Replay ``log`` in order through each solver, ``rounds`` times, solvers interleaved.

    Each round sets every solver up afresh (a warm start or cache starts cold, as in a
    new daemon) and runs them in a rotated order; the collector is off during the timed
    calls of every solver alike. ``warm_passes``: untimed passes over ``log`` with the same
    solver before the timed one (the warm start's factor cache has then met every set).
    """
    out = {n: Replay() for n in names}
    k = len(log)
    for r in range(rounds):
        order = list(names[r % len(names):]) + list(names[:r % len(names)])
        for name in order:
            progress(f"qp round {r + 1}/{rounds}: {name}")
            d = fresh(data)
            s = make(name, max_iter)
            with quiet_stdout():
                s.setup(d)
            res = out[name]
            if isinstance(s, CvxpyParam):
                res.note = f"cvxpy chose {s.solver_name}"
            t = np.empty(k)
            first = r == 0
            if first:
                res.xs = np.empty((k, d.n))
                res.iters = np.empty(k, dtype=np.int64)
                res.status = np.empty(k, dtype=np.int64)
                res.paths = np.empty(k, dtype=np.int64)
            gc.collect()
            gc.disable()
            try:
                with quiet_stdout():
                    for _ in range(warm_passes):  # untimed: the factor cache meets the sets
                        for rec in log:
                            load(d, rec)
                            s.solve()
                    for i, rec in enumerate(log):
                        load(d, rec)
                        t0 = time.perf_counter_ns()
                        st = s.solve()
                        t[i] = (time.perf_counter_ns() - t0) * 1e-3
                        if first:
                            res.xs[i] = s.x  # type: ignore[index]
                            res.iters[i] = s.iterations  # type: ignore[index]
                            res.status[i] = st  # type: ignore[index]
                            res.paths[i] = s.path  # type: ignore[index]
            finally:
                gc.enable()
            res.times_us.append(t)
    return out


def references(data: QpData, log: Sequence[QpRecord],
               hints: dict[str, FloatArray] | None = None,
               progress: Callable[[str], None] = lambda s: None) -> tuple[FloatArray, int]:
    """Certified optimum of every QP of ``log`` (:mod:`tools.bench_exact`), and how many
    could not be certified (those keep daqp's answer)."""
    ref = ExactReference(data)
    d = fresh(data)
    dq = DaqpDirect()
    dq.setup(d)
    out = np.empty((len(log), data.n))
    for i, (f, lo, hi) in enumerate(log):
        if i % 500 == 0:
            progress(f"exact reference {i}/{len(log)}")
        load(d, (f, lo, hi))
        st = dq.solve()
        h = [dq.x.copy()] if st == SOLVED else []
        if hints:
            h += [v[i] for v in hints.values()]
        out[i], _ = ref.solve(f, lo, hi, h, dq.active_set() if st == SOLVED else None)
    return out, ref.unverified


def accuracy(data: QpData, log: Sequence[QpRecord], xs: FloatArray, status: NDArray[np.int64],
             ref: FloatArray) -> tuple[float, float, int]:
    """``(max |x - x*|, max constraint violation, failed solves)`` over the solved QPs."""
    ok = status == SOLVED
    err = float(np.abs(xs[ok] - ref[ok]).max()) if ok.any() else float("nan")
    viol = max((max_violation(data, xs[i], lo, hi) for i, (_f, lo, hi) in enumerate(log)
                if ok[i]), default=float("nan"))
    return err, viol, int((~ok).sum())


def summary(res: dict[str, Replay], ours: str = "maglev_rt") -> dict[str, dict[str, Any]]:
    """Medians, p99, maxima, iterations and per-round ratios to ``ours``."""
    out: dict[str, dict[str, Any]] = {}
    for name, r in res.items():
        allt = np.concatenate(r.times_us)
        per_round = [float(np.median(t)) for t in r.times_us]
        ratios = ([p / float(np.median(o)) for p, o in zip(per_round, res[ours].times_us,
                                                            strict=True)]
                  if ours in res else [])
        assert r.iters is not None
        out[name] = {"median_us": float(np.median(allt)), "p99_us": float(np.percentile(allt, 99)),
                     "max_us": float(allt.max()), "iters_median": float(np.median(r.iters)),
                     "median_us_per_round": per_round,
                     "ratio_to_maglev_rt_per_round": ratios,
                     "p99_ratio_to_maglev_rt": (float(np.percentile(allt, 99)) / float(
                         np.percentile(np.concatenate(res[ours].times_us), 99))
                         if ours in res else None),
                     "note": r.note}
    return out


# ------------------------------------------------------------------- scaling
def _plain_cond(ctrl: MpcController) -> float:
    """cond of the QP Hessian the plain formulation would have (moves, and the slack's
    1e-2 when the output limits are soft), from the controller's plain ``P``."""
    m = ctrl.settings.control_horizon
    h = ctrl.p_a.T @ ctrl.p_a + ctrl.settings.rho * np.eye(m)
    if ctrl.soft:
        h = np.block([[h, np.zeros((m, 1))], [np.zeros((1, m)), np.full((1, 1), 1e-2)]])
    return float(np.linalg.cond(h))


#: The scaling study's extra row: the daemon's solver on the plain formulation
#: (``controller.prediction = "plain"``, the moves as the QP's variables).
PLAIN = "maglev_rt_plain"


def scaling_point(n_pred: int, n_ctrl: int, names: Sequence[str], seconds: float, rounds: int,
                  progress: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """Controller step time and accuracy per solver at horizon ``N``, control horizon ``M``.

    A closed-loop virtual-time run (200 Hz, 0.85 V steps and reversals, 0.01 V noise,
    recorded with the warm start around daqp) gives the controller's inputs; each solver's
    controller (the daemon's default, conditioned formulation; plus :data:`PLAIN`, the
    daemon's solver on the plain one) then replays them in order, rounds interleaved. The
    moves and slack each applies are compared, in volts, with those of the certified
    optimum of the conditioned QP (a change of variables of the same problem, whose
    doubles keep the optimum at every N; the plain QP's do not beyond N ~ 50).
    """
    ov = run_overrides(0.01, 0.9, (-3.0, 5.0), PROFILE, 0)
    ov.update({"controller.prediction_horizon": n_pred, "controller.control_horizon": n_ctrl})
    cfg = with_overrides(Config(), ov)
    rec = Recorder(WarmStartSolver(DaqpSolver()))
    s = build_session(cfg, "virtual", seconds, solver=rec)
    inputs: list[tuple[float, float, float, float, float]] = []
    xis: list[FloatArray] = []
    ctrl = s.controller
    assert isinstance(ctrl, MpcController), "the scaling study runs one (unscheduled) model"
    step = ctrl.step

    def spy(y: float, yd: float, u: float, r: float, d: float = 0.0) -> int:
        inputs.append((y, yd, u, r, d))
        st = step(y, yd, u, r, d)
        xis.append(ctrl._xi.copy())
        return st

    ctrl.step = spy  # type: ignore[method-assign, assignment]
    s.run()
    log = rec.log
    all_names = [*names, PLAIN] if "maglev_rt" in names else list(names)
    plain_settings = dataclasses.replace(ctrl.settings, prediction="plain")
    point: dict[str, Any] = {"N": n_pred, "M": n_ctrl, "qps": len(log),
                             "cond_H": float(np.linalg.cond(ctrl.qp.h)),
                             "cond_H_plain": _plain_cond(ctrl),
                             "prediction": ctrl.settings.prediction}
    setup_failed: dict[str, str] = {}
    moves: dict[str, FloatArray] = {}
    xs: dict[str, FloatArray] = {}
    st: dict[str, NDArray[np.int64]] = {}
    times: dict[str, list[float]] = {n: [] for n in all_names}
    for r in range(rounds):
        order = list(all_names[r % len(all_names):]) + list(all_names[:r % len(all_names)])
        for name in order:
            progress(f"scaling N={n_pred} M={n_ctrl} round {r + 1}: {name}")
            try:
                with quiet_stdout():
                    c = (MpcController(s.model, plain_settings, make("maglev_rt"))
                         if name == PLAIN else MpcController(s.model, ctrl.settings, make(name)))
            except (ValueError, ArithmeticError) as e:  # e.g. the plain H singular in doubles
                setup_failed[name] = f"setup failed: {type(e).__name__}: {e}"
                continue
            solver = c.solver
            assert solver is not None
            if r == 0:
                moves[name] = np.empty((len(inputs), n_ctrl + 1))
                xs[name] = np.empty((len(inputs), c.qp.n))
                st[name] = np.empty(len(inputs), dtype=np.int64)
            gc.collect()
            gc.disable()
            try:
                with quiet_stdout():
                    for i, args in enumerate(inputs):
                        t0 = time.perf_counter_ns()
                        status = c.step(*args)
                        times[name].append((time.perf_counter_ns() - t0) * 1e-3)
                        if r == 0:
                            moves[name][i, :n_ctrl] = c.candidate_v
                            moves[name][i, n_ctrl] = c.slack_v
                            xs[name][i] = solver.x
                            st[name][i] = status
            finally:
                gc.enable()
    progress(f"scaling N={n_pred} M={n_ctrl}: exact reference")
    ref, unverified = references(ctrl.qp, log, {k: v for k, v in xs.items()
                                                if k in ("piqp", "quadprog")})
    point["unverified_references"] = unverified
    ref_moves = np.empty((len(log), n_ctrl + 1))
    for i, x in enumerate(ref):
        ref_moves[i, :n_ctrl] = ctrl._l @ x[:n_ctrl] + ctrl._lx @ xis[i]
        ref_moves[i, n_ctrl] = x[-1] if ctrl.soft else 0.0
    for name in all_names:
        if name in setup_failed:
            point[name] = {"median_us": float("nan"), "p99_us": float("nan"),
                           "max_err": float("nan"), "failures": len(inputs),
                           "note": setup_failed[name]}
            continue
        ok = st[name] == SOLVED
        err = float(np.abs(moves[name][ok] - ref_moves[ok]).max()) if ok.any() else float("nan")
        point[name] = {"median_us": float(np.median(times[name])),
                       "p99_us": float(np.percentile(times[name], 99)),
                       "max_err": err, "failures": int((~ok).sum())}
    return point
