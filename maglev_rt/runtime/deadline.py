"""Deadline monitor: budgets for the cycle and the QP, fallback reasons, fault streaks
(README, "Deadline monitor"). With a virtual clock only statuses count (``enforce_time``).
"""

from __future__ import annotations

import numpy as np

from maglev_rt.config.schema import DeadlineConfig
from maglev_rt.control.codes import (
    COMPUTE_OVERRUN,
    OK,
    QP_FAILED,
    QP_LATE,
    QP_MAX_ITER,
    REASON_NAMES,
)
from maglev_rt.control.qp import MAX_ITER, SOLVED, TIME_LIMIT


class DeadlineMonitor:
    """Per-cycle judgement of the controller's timing and status.

    Parameters
    ----------
    budgets : the ``[deadline]`` section: ``compute_budget_fraction`` (wake-up to the write)
        and ``qp_budget_fraction`` (the QP solve), fractions of the period;
        ``fault_after_misses`` consecutive misses/failures make a fault.
    period_s : loop period, s.
    enforce_time : compare times to the budgets (False with a virtual clock).

    Attributes
    ----------
    counts : (5,) int64, cycles per reason (index = reason code; ``counts[0]`` = clean).
    streak : current run of consecutive bad cycles.
    """

    def __init__(self, budgets: DeadlineConfig, period_s: float,
                 enforce_time: bool = True) -> None:
        self.compute_budget_ns = int(budgets.compute_budget_fraction * period_s * 1e9)
        self.qp_budget_ns = int(budgets.qp_budget_fraction * period_s * 1e9)
        self.fault_after = budgets.fault_after_misses
        self.enforce_time = enforce_time
        self.counts = np.zeros(len(REASON_NAMES), dtype=np.int64)
        self.streak = 0

    def judge_qp(self, status: int, solve_ns: int) -> int:
        """Reason code for this QP (``OK`` when its answer may be used)."""
        if status == MAX_ITER:
            return QP_MAX_ITER
        if status == TIME_LIMIT:  # the solver stopped at the QP budget: late
            return QP_LATE
        if status != SOLVED:
            return QP_FAILED
        if self.enforce_time and solve_ns > self.qp_budget_ns:
            return QP_LATE
        return OK

    def end_cycle(self, reason: int, compute_ns: int) -> bool:
        """Close the cycle's books; True when the streak has reached a fault."""
        if reason == OK and self.enforce_time and compute_ns > self.compute_budget_ns:
            reason = COMPUTE_OVERRUN
        self.counts[reason] += 1
        if reason == OK:
            self.streak = 0
            return False
        self.streak += 1
        return self.streak >= self.fault_after
