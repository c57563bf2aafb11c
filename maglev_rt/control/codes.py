"""One home for the name of every code the daemon records or shows.

QP paths (``/qp/path``, the summary's ``qp_paths``), QP statuses (``/qp/status``), deadline
reasons (``/qp/miss``, ``fallbacks``), supervisor states (``/state``, ``status``) and event
kinds (``/events`` and the daemon's output, with their level). The codes are defined here,
in the lowest layer that has any of them (``maglev_rt.control``), and imported by
:mod:`maglev_rt.control.qp`, :mod:`maglev_rt.runtime.deadline`,
:mod:`maglev_rt.runtime.supervisor`, the telemetry legend, the CLI, the plots
(``tools/plot_recording.py``) and checked against README.md by ``tests/test_telemetry.py``.
It imports nothing (the telemetry writer's child process imports it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

# Which path produced the QP's answer (``qp.QpSolver.path``; -1 in the stats: none ran).
PATH_NONE = -1
PATH_WARM = 0
PATH_FULL = 1
PATH_FALLBACK = 2  # set by the deadline monitor, never by a solver
PATH_UNCONSTRAINED = 3
PATH_CONTINUED = 4  # the warm start's active-set continuation certified the optimum
PATH_INEXACT = 5  # the backend solved but nothing certified its answer (see WarmStartSolver)
PATH_NAMES = {PATH_WARM: "warm", PATH_FULL: "full", PATH_FALLBACK: "fallback",
              PATH_UNCONSTRAINED: "unconstrained", PATH_CONTINUED: "continued",
              PATH_INEXACT: "inexact"}
#: Every value of ``/qp/path`` (the stats' ``qp_path``), -1 included.
PATH_CODES = {PATH_NONE: "no controller ran", **PATH_NAMES}

# The QP's status (``qp.QpSolver.solve``; -1 in the stats: none ran).
SOLVED = 0
MAX_ITER = 1
INFEASIBLE = 2
NUMERICS = 3
FAILED = 4
TIME_LIMIT = 5  # the warm start stopped at its time budget (QpSolver.time_budget_ns)
BAD_DATA = 6  # a NaN or an infinity in f, lo or hi: no solver was run (QpSolver.solve)
BAD_ANSWER = 7  # the answer is not finite or outside a bound or row (QpSolver.answer_tol)
STATUS_NAMES = {SOLVED: "solved", MAX_ITER: "max_iter", INFEASIBLE: "infeasible",
                NUMERICS: "numerics", FAILED: "failed", TIME_LIMIT: "time_limit",
                BAD_DATA: "bad_data", BAD_ANSWER: "bad_answer"}
#: Every value of ``/qp/status``, -1 included.
STATUS_CODES = {-1: "none ran", **STATUS_NAMES}

# Why a cycle missed (``runtime.deadline``): ``/qp/miss``, the summary's ``fallbacks``.
OK, QP_LATE, QP_FAILED, QP_MAX_ITER, COMPUTE_OVERRUN = range(5)
REASON_NAMES = ("ok", "qp_late", "qp_failed", "qp_max_iter", "compute_overrun")

# The supervisor's states (``runtime.supervisor``): ``/state``, ``status``, ``final_state``.
STARTING, CAPTURING, RUNNING, LANDING, RAMP_DOWN, SAFE = range(6)
STATE_NAMES = ("starting", "capturing", "running", "landing", "ramp_down", "safe")

#: Event kind -> level (Rerun's TextLog level; the daemon's output prints INFO on stdout,
#: WARN as ``warning:`` and ERROR as ``error:`` on stderr). The supervisor makes ``state``,
#: ``fault``, ``stop``, ``setpoint``, ``info``; :mod:`maglev_rt.services.audit` the others
#: (``config``: an accepted ``ctl set``).
EVENT_LEVELS = {"state": "INFO", "fault": "ERROR", "stop": "INFO", "info": "INFO",
                "setpoint": "INFO", "ctl": "INFO", "config": "INFO", "refused": "WARN",
                "fallback": "WARN", "telemetry": "WARN"}


def legend(names: Mapping[int, str] | Sequence[str]) -> str:
    """``"0 warm, 1 full, ..."``: every code with its name, in code order."""
    items = names.items() if isinstance(names, Mapping) else enumerate(names)
    return ", ".join(f"{k} {n}" for k, n in sorted(items))
