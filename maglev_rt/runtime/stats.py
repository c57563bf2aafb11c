"""Per-cycle statistics in preallocated arrays: a single-producer ring.

The control thread writes row ``count % capacity`` of every column, then increments
``count`` (the publish step: a plain int store, atomic under the GIL). Readers on other
threads (telemetry, status) read rows below ``count`` and detect rows overwritten before
they were read (``count - capacity``), so the control thread never waits for anyone.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: Column name -> dtype. Units are in the names.
COLUMNS: dict[str, type] = {
    "cycle": np.int64,          # cycle number (sequence timeline)
    "t_s": np.float64,          # time since start of the loop, s
    "y_v": np.float64,          # sensor reading used (NaN if unusable)
    "r_v": np.float64,          # reference
    "ydot_v_per_s": np.float64,  # estimated rate
    "d_v": np.float64,          # estimated input disturbance
    "u_cmd_v": np.float64,      # what the controller (or fallback/safe ramp) asked for
    "u_v": np.float64,          # what was written (after saturation and slew)
    "du_v": np.float64,         # written move u[k] - u[k-1]
    "du_cmd_v": np.float64,     # the controller's move (before the limits; 0 when none)
    "slack_v": np.float64,      # output-constraint slack of the QP
    "qp_path": np.int8,         # qp.PATH_*: qp.PATH_NAMES, -1 none
    "qp_status": np.int8,       # qp status, -1 when no QP ran
    "qp_iters": np.int16,       # backend iterations
    "qp_us": np.float64,        # QP solve time
    "lateness_us": np.float64,  # wake-up lateness against the absolute deadline
    "compute_us": np.float64,   # wake to end of write
    "read_us": np.float64,
    "estimate_us": np.float64,
    "control_us": np.float64,
    "write_us": np.float64,
    "state": np.int8,           # supervisor state
    "miss": np.int8,            # deadline-monitor reason of this cycle (0 = none)
    "skipped": np.int16,        # periods skipped just before this cycle (overrun)
    "sample_to_command_us": np.float64,  # sample arrival to command written (NaN: stale)
}


class CycleStats:
    """The ring of per-cycle rows.

    Parameters
    ----------
    capacity : rows kept (older rows are overwritten).

    Attributes
    ----------
    count : rows written so far (the next row goes to ``count % capacity``).
    col : column name -> (capacity,) array.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.count = 0
        self.col: dict[str, NDArray] = {k: np.zeros(capacity, dtype=t) for k, t in COLUMNS.items()}

    def retained(self, name: str) -> NDArray:
        """The retained rows of a column in time order (a copy; off the control thread)."""
        a = self.col[name]
        if self.count <= self.capacity:
            return a[:self.count].copy()
        i = self.count % self.capacity
        return np.concatenate([a[i:], a[:i]])

    def rows(self, name: str, start: int, stop: int) -> NDArray:
        """Rows ``start <= cycle index < stop`` of a column (a copy); the caller checks
        that ``start >= count - capacity`` (not yet overwritten)."""
        a = self.col[name]
        i, j = start % self.capacity, stop % self.capacity
        if stop - start <= 0:
            return a[:0].copy()
        if i < j:
            return a[i:j].copy()
        return np.concatenate([a[i:], a[:j]])


def percentiles(values: NDArray) -> dict[str, float]:
    """``{"p50", "p99", "max"}`` of finite values (NaN-free; 0s when empty)."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}
