"""A sequence of MPC QPs recorded from closed-loop runs of the daemon, with every kind of
constraint active in part of it (the test suite's and the benchmark's common input).

The runs keep the settings the sequence was designed with, the paper's
(:data:`tools.paper_scenarios.PAPER_PROFILE`: rho = 1, the steps unramped, the Kalman filter
without its disturbance state), not the rig defaults: with the defaults' rho = 8 and ramped
steps the rate and input limits almost never bind (1 QP of 10,867 each), and the figures
BENCHMARKS.md compares across commits stay those of the same problems.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.config import Config, with_overrides
from maglev_rt.control.qp import PiqpSolver, QpData, QpSolver, WarmStartSolver
from maglev_rt.runtime.session import build_session
from tools.paper_scenarios import PAPER_PROFILE

FloatArray = NDArray[np.float64]
QpRecord = tuple[FloatArray, FloatArray, FloatArray]


class Recorder(QpSolver):
    """Delegates to a real solver; keeps a copy of every QP and of the controller's inputs."""

    def __init__(self, inner: QpSolver) -> None:
        super().__init__()
        self.inner = inner
        self.name = "recorder"
        self.log: list[QpRecord] = []

    def _setup(self, data: QpData) -> None:
        self.inner.setup(data)

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        self.log.append((d.f.copy(), d.lo.copy(), d.hi.copy()))
        st = self.inner.solve()
        np.copyto(self.x, self.inner.x)
        self.iterations, self.path = self.inner.iterations, self.inner.path
        return st

    def reset(self) -> None:
        getattr(self.inner, "reset", lambda: None)()


#: 0.85 V steps and reversals (the paper's section 5.2 amplitude).
PROFILE = [{"t_s": 0.0, "r_v": 0.85}, {"t_s": 0.6, "r_v": -0.85}, {"t_s": 1.2, "r_v": 0.5},
           {"t_s": 1.8, "r_v": -0.6}, {"t_s": 2.4, "r_v": 0.0}]
_SMALL = [{"t_s": 0.0, "r_v": 0.3}, {"t_s": 0.5, "r_v": -0.3}, {"t_s": 1.0, "r_v": 0.0}]
#: What the bench's output says of the runs' settings (see the module's docstring).
RECORDED_WITH = ("the paper's tuning (tools/paper_scenarios.py PAPER_PROFILE: rho 1, steps "
                 "unramped, a Kalman filter without disturbance state)")
#: (noise V, |y| limit V, (u_min, u_max) V, profile): rate, input and output limits each
#: active in part of the sequence (a narrowed u range makes the input constraint bind).
RUNS = [(0.0, 0.9, (-3.0, 5.0), PROFILE), (0.01, 0.9, (-3.0, 5.0), PROFILE),
        (0.005, 0.95, (2.1, 3.1), _SMALL), (0.01, 0.35, (2.1, 3.1), _SMALL)]


def run_overrides(noise: float, y_lim: float, u_range: tuple[float, float],
                  profile: list[dict[str, float]], seed: int) -> dict[str, Any]:
    """Config overrides of one recording run (on :data:`PAPER_PROFILE`)."""
    return PAPER_PROFILE | {
        "rig.u_min_v": u_range[0], "rig.u_max_v": u_range[1], "safety.safe_u_v": u_range[0],
        "reference.profile": profile, "reference.repeat": True,
        "controller.y_min_v": -y_lim, "controller.y_max_v": y_lim,
        "hal.sim.noise_std_v": noise, "hal.sim.seed": seed,
        "estimator.kind": "kalman", "estimator.measurement_std_v": max(noise, 1e-3),
        "safety.y_min_v": -2.0, "safety.y_max_v": 2.0, "safety.landing_y_v": 0.0}


def record_sequence(seconds_per_run: float) -> tuple[QpData, list[QpRecord]]:
    """QPs from closed-loop virtual-time runs of the daemon (:func:`run_overrides`, 200 Hz).

    One QP per period of each run and of its landing to 0 V (none where the reading is
    already at 0 V or larger, lower: such a landing is over at once).

    The QPs are those of ``controller.prediction = "plain"`` (the moves as variables, as
    recorded for every benchmark since a85120e, so that runs compare the same problems and
    the variables read as moves and slack); the default conditioned formulation is a
    change of variables of the same problems (``tests/test_mpc.py``).
    """
    log: list[QpRecord] = []
    data: QpData | None = None
    for seed, (noise, y_lim, u_range, profile) in enumerate(RUNS):
        ov = run_overrides(noise, y_lim, u_range, profile, seed)
        ov["controller.prediction"] = "plain"
        cfg = with_overrides(Config(), ov)
        rec = Recorder(WarmStartSolver(PiqpSolver(max_iter=100)))
        s = build_session(cfg, "virtual", seconds_per_run, solver=rec)
        s.run()
        if s.supervisor.fault_reason:
            raise RuntimeError(f"recording run {seed} faulted: {s.supervisor.fault_reason}")
        log += rec.log
        data = s.controller.qp
    assert data is not None
    return data, log


def fresh(data: QpData) -> QpData:
    """A new :class:`QpData` with the same structure (and current bounds)."""
    d = QpData(data.h, data.g, data.xl, data.xu)
    d.f[:], d.lo[:], d.hi[:] = data.f, data.lo, data.hi
    return d


def load(d: QpData, rec: QpRecord) -> None:
    """Write one recorded QP's ``f``, ``lo``, ``hi`` into ``d`` in place."""
    f, lo, hi = rec
    np.copyto(d.f, f)
    np.copyto(d.lo, lo)
    np.copyto(d.hi, hi)


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.qp_sequence``: record the sequence, print its shape, save it."""
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m tools.qp_sequence",
        description="Record the benchmark's QP sequence: 4 closed-loop virtual-time runs of "
        "the daemon at 200 Hz (0.85 V steps and reversals; noise, output and input limits "
        "varied so that every kind of constraint is active in part of it), the QPs of the "
        "plain formulation. Prints its size; --save writes it as .npz (h, g, xl, xu and "
        "the per-QP f, lo, hi).",
        epilog="example: python -m tools.qp_sequence --record-s 2.6 --save seq.npz")
    ap.add_argument("--record-s", type=float, default=2.6,
                    help="simulated seconds of each recording run (default 2.6)")
    ap.add_argument("--save", metavar="PATH.npz", help="write the sequence")
    a = ap.parse_args(argv)
    if not a.record_s > 0:
        ap.error("--record-s must be > 0")
    data, log = record_sequence(a.record_s)
    print(f"{len(log)} QPs, {data.n} variables, {data.m} rows plus the box, recorded with "
          f"{RECORDED_WITH}")
    if a.save:
        np.savez(a.save, h=data.h, g=data.g, xl=data.xl, xu=data.xu,
                 f=np.array([r[0] for r in log]), lo=np.array([r[1] for r in log]),
                 hi=np.array([r[2] for r in log]))
        print(f"wrote {a.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
