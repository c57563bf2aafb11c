"""Per-cycle statistics in preallocated arrays: a single-producer ring, and its summary.

The control thread writes row ``count % capacity`` (:meth:`CycleStats.record`: one
structured row, every column at once), then increments ``count`` (the publish step: a
plain int store, atomic under the GIL). Readers on other
threads (telemetry, status, the summary) read rows below ``count`` and detect rows
overwritten before they were read (``count - capacity``), so on the real clock the control
thread never waits for anyone.

In virtual time there is no real time to protect: a reader registered with
:meth:`CycleStats.add_reader` is waited for (:meth:`CycleStats.wait_for_readers`, called by
the loop before each cycle) instead of losing rows, so a virtual run's recording and summary
hold every cycle.

Memory is bounded whatever the run's length: the ring holds at most
:data:`MAX_WINDOW_ROWS` rows (a rolling window), and :class:`RunSummary` folds every row
into counters and streaming percentiles (:class:`LogHistogram`) for the end-of-run summary.
"""

from __future__ import annotations

import math
import struct
import threading

import numpy as np
from numpy.typing import NDArray

#: Longest rolling window of the ring, rows (65,536: 5.5 min at 200 Hz, ~9.5 MB).
MAX_WINDOW_ROWS = 1 << 16

#: A virtual-time loop waits at most this long for a reader that makes no progress, s;
#: then the reader is declared stalled and loses rows (counted) instead.
READER_STALL_S = 60.0

#: Column name -> dtype, in the order of a row (:meth:`CycleStats.record`). Units are in
#: the names.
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


#: One row as ``struct`` packs it: native order, no padding, as the table's packed dtype.
_CODES: dict[type, str] = {np.int64: "q", np.float64: "d", np.int8: "b", np.int16: "h"}
ROW = struct.Struct("=" + "".join(_CODES[t] for t in COLUMNS.values()))


class CycleStats:
    """The ring of per-cycle rows.

    Parameters
    ----------
    capacity : rows kept (older rows are overwritten).

    Attributes
    ----------
    count : rows written so far (the next row goes to ``count % capacity``).
    table : the (capacity,) structured array of the rows (fields: :data:`COLUMNS`).
    col : column name -> (capacity,) array (a view of ``table``'s field).
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.count = 0
        self.table = np.zeros(capacity, dtype=list(COLUMNS.items()))
        self.col: dict[str, NDArray] = {k: self.table[k] for k in COLUMNS}
        assert self.table.dtype.itemsize == ROW.size
        self._bytes = self.table.data.cast("B")  # made once: no buffer export per row
        self._pack = ROW.pack_into
        self.readers: list[StatsReader] = []
        self._cond = threading.Condition()

    def record(self, cycle: int, t_s: float, y_v: float, r_v: float, ydot_v_per_s: float,
               d_v: float, u_cmd_v: float, u_v: float, du_v: float, du_cmd_v: float,
               slack_v: float, qp_path: int, qp_status: int, qp_iters: int, qp_us: float,
               lateness_us: float, compute_us: float, read_us: float, estimate_us: float,
               control_us: float, write_us: float, state: int, miss: int, skipped: int,
               sample_to_command_us: float) -> None:
        """Write one row (the columns of :data:`COLUMNS`, in order; the control thread, once
        per cycle) and publish it. It allocates nothing: the values go to
        ``Struct.pack_into`` as arguments, into the table's bytes (no tuple, no buffer export).
        """
        self._pack(self._bytes, (self.count % self.capacity) * ROW.size, cycle, t_s, y_v, r_v,
                   ydot_v_per_s, d_v, u_cmd_v, u_v, du_v, du_cmd_v, slack_v, qp_path,
                   qp_status, qp_iters, qp_us, lateness_us, compute_us, read_us, estimate_us,
                   control_us, write_us, state, miss, skipped, sample_to_command_us)
        self.count += 1

    def add_reader(self, name: str, window: int) -> StatsReader:
        """Register a reader that may lag at most ``window`` rows (< ``capacity``)."""
        r = StatsReader(name, max(1, min(window, self.capacity - 1)))
        self.readers.append(r)
        return r

    def advance(self, reader: StatsReader, next_row: int) -> None:
        """``reader`` has consumed every row below ``next_row`` (wakes a waiting loop)."""
        with self._cond:
            reader.next_row = next_row
            self._cond.notify_all()

    def release(self, reader: StatsReader) -> None:
        """``reader`` reads no more (finished, or its consumer died): never wait for it."""
        with self._cond:
            reader.active = False
            self._cond.notify_all()

    def wait_for_readers(self) -> None:
        """Virtual time only: block until writing row ``count`` loses no active reader's
        row. A reader that does not advance for :data:`READER_STALL_S` is released
        (``stalled``) and the loop goes on."""
        n = self.count
        for r in self.readers:
            if r.active and n - r.next_row >= r.window:
                r.wake.set()
                with self._cond:
                    while r.active and self.count - r.next_row >= r.window:
                        before = r.next_row
                        if not self._cond.wait(READER_STALL_S) and r.next_row == before:
                            r.active = False
                            r.stalled = True

    def retained(self, name: str) -> NDArray:
        """The retained rows of a column in time order (a copy; off the control thread)."""
        return self.rows(name, max(0, self.count - self.capacity), self.count)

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


class StatsReader:
    """A consumer of the ring (see :meth:`CycleStats.add_reader`).

    Attributes
    ----------
    name : who reads (messages).
    window : rows it may lag behind ``count``.
    next_row : the first row it has not consumed.
    active : False once released (or stalled): the loop no longer waits for it.
    stalled : it made no progress for :data:`READER_STALL_S` while the loop waited.
    wake : set when the loop waits for it (drain now).
    """

    def __init__(self, name: str, window: int) -> None:
        self.name = name
        self.window = window
        self.next_row = 0
        self.active = True
        self.stalled = False
        self.wake = threading.Event()


class LogHistogram:
    """Streaming percentiles of non-negative values: counts in log-spaced bins.

    Bin edges grow by ``ratio`` from ``lo`` up to ``hi`` (values at or below ``lo``,
    including negatives and zero, share the first bin; above ``hi`` the last). A
    percentile is the geometric middle of its bin, clipped to the exact minimum and
    maximum seen, so its relative error is below ``(ratio - 1) / 2`` (0.25 % by default)
    for values in ``[lo, hi]``. Fixed memory (~40 kB), whatever the number of values.
    """

    def __init__(self, lo: float = 0.01, hi: float = 1e9, ratio: float = 1.005) -> None:
        nbins = math.ceil(math.log(hi / lo) / math.log(ratio))
        self.edges = lo * ratio ** np.arange(nbins + 1)
        self.mid = np.empty(nbins + 2)
        self.mid[0] = lo
        self.mid[1:-1] = np.sqrt(self.edges[:-1] * self.edges[1:])
        self.mid[-1] = hi
        self.counts = np.zeros(nbins + 2, dtype=np.int64)
        self.n = 0
        self.min = math.inf
        self.max = -math.inf

    def add(self, values: NDArray) -> None:
        """Count the finite values of ``values``."""
        v = values[np.isfinite(values)]
        if v.size == 0:
            return
        np.add.at(self.counts, np.searchsorted(self.edges, v, side="left"), 1)
        self.n += int(v.size)
        self.min = min(self.min, float(v.min()))
        self.max = max(self.max, float(v.max()))

    def percentiles(self) -> dict[str, float]:
        """``{"p50", "p99", "max"}`` (0s when empty), as :func:`percentiles` gives."""
        if self.n == 0:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        cum = np.cumsum(self.counts)

        def q(f: float) -> float:
            i = int(np.searchsorted(cum, f * (self.n - 1) + 1, side="left"))
            return float(min(max(self.mid[i], self.min), self.max))

        return {"p50": q(0.50), "p99": q(0.99), "max": self.max}


class RunSummary:
    """Everything the end-of-run summary needs, folded row by row off the control thread.

    Counts per QP path, fallbacks per deadline reason (or a bad sample), the tracking error
    while running (sum of squares), and streaming percentiles of lateness, cycle and QP
    time. :meth:`fold` consumes rows ``[next_row, count)`` of the ring; a thread
    (:meth:`start`) folds every ``interval_s``, and in virtual time the loop waits for it
    (it is a registered reader). Exact percentiles are used instead when the whole run is
    still in the ring (:meth:`percentiles`).
    """

    def __init__(self, stats: CycleStats, n_paths: int, n_reasons: int, running_state: int,
                 fallback_path: int, interval_s: float = 0.5) -> None:
        self.stats = stats
        self.reader = stats.add_reader("summary", stats.capacity - 1)
        self.paths = np.zeros(n_paths, dtype=np.int64)
        self.fallbacks = np.zeros(n_reasons, dtype=np.int64)
        self.err_sq = 0.0
        self.err_n = 0
        self.lost_rows = 0
        self.hist = {k: LogHistogram() for k in ("lateness_us", "compute_us", "qp_us",
                                                 "sample_to_command_us")}
        self._running = running_state
        self._fallback = fallback_path
        self._interval_s = interval_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def fold(self) -> None:
        """Fold every row published so far (thread-safe)."""
        with self._lock:
            st, r = self.stats, self.reader
            n = st.count
            lo = max(r.next_row, n - st.capacity + 1)
            self.lost_rows += lo - r.next_row
            if n > lo:
                c = {k: st.rows(k, lo, n) for k in ("qp_path", "miss", "state", "y_v", "r_v",
                                                     "lateness_us", "compute_us", "qp_us",
                                                     "sample_to_command_us")}
                path = c["qp_path"]
                ok = path >= 0
                self.paths += np.bincount(path[ok], minlength=self.paths.size)[:self.paths.size]
                fb = path == self._fallback
                self.fallbacks += np.bincount(c["miss"][fb],
                                              minlength=self.fallbacks.size)[:self.fallbacks.size]
                err = (c["r_v"] - c["y_v"])[c["state"] == self._running]
                err = err[np.isfinite(err)]
                self.err_sq += float(np.sum(err**2))
                self.err_n += int(err.size)
                for k, h in self.hist.items():
                    h.add(c[k][ok] if k == "qp_us" else c[k])
            st.advance(r, n)

    def percentiles(self, name: str) -> dict[str, float]:
        """p50/p99/max of ``lateness_us``, ``compute_us``, ``qp_us`` or
        ``sample_to_command_us`` over the whole run."""
        st = self.stats
        if st.count <= st.capacity:  # everything still in the ring: exact
            v = st.retained(name)
            return percentiles(v[st.retained("qp_path") >= 0] if name == "qp_us" else v)
        return self.hist[name].percentiles()

    def start(self) -> RunSummary:
        self._thread = threading.Thread(target=self._run, name="maglev-summary", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and fold the rest."""
        self._stop.set()
        self.reader.wake.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self.fold()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.reader.wake.wait(self._interval_s)
            self.reader.wake.clear()
            self.fold()


def percentiles(values: NDArray) -> dict[str, float]:
    """``{"p50", "p99", "max"}`` of finite values (NaN-free; 0s when empty)."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}
