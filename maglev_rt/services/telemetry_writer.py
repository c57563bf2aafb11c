"""The Rerun side of telemetry: entity paths, default blueprint, the writer of rows.

One piece (over 450 lines): it is everything the writer child process imports (one module
besides Rerun and numpy), and its protocol, entity paths and blueprint describe one recording.

:class:`RerunWriter` owns one :class:`rerun.RecordingStream` (application id ``maglev_rt``,
one recording id per run) and its sinks; it turns batches of ring rows into
``rr.send_columns`` calls (one per entity). It runs either in a child process
(:func:`child_main`, the default: the Rerun SDK's Python work then never holds the control
process's GIL) or on the writer thread of the daemon process (``mode="thread"``); see
:mod:`maglev_rt.services.telemetry` for why.

Sinks: a ``.rrd`` file (``rr.FileSink``), a gRPC server bound to ``bind_ip`` only
(``rr.GrpcServerSink(bind_ip=...)``; never ``rr.serve_grpc`` / ``rr.serve_web_viewer``, which
bind 0.0.0.0), optionally a client connection to a viewer (``rr.GrpcSink(url)``). With a
size or time limit on the file (``telemetry.max_file_mb``, ``rotate_s``) the file has a
recording stream of its own, replaced at each split by one on the next numbered file
(:mod:`maglev_rt.services.rrd_files`); the live sinks never see a split.

Entity paths, their timelines (``t``, ``cycle``) and content: the table in README.md,
"Watching it live, and recordings"; the stats column(s) behind each scalar: :data:`SERIES`.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import signal
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.codes import (
    EVENT_LEVELS,
    PATH_CODES,
    REASON_NAMES,
    STATE_NAMES,
    STATUS_CODES,
    legend,
)

APPLICATION_ID = "maglev_rt"

#: Longest wait for the recording's bytes to reach the file after a batch, s. Rerun's file
#: writer, meeting a full disk, either says so at once or makes the flush wait out its
#: timeout (and a later ``disconnect`` hang): so the wait is short, and after a failure the
#: writer never disconnects the stream (the child process simply exits).
FLUSH_TIMEOUT_S = 2.0

#: Longest wait for a new file's header, blueprint and static data to reach it, s (before
#: any row is sent): from then on the file has a readable prefix that a failed write cuts
#: back to, however early the disk fills up.
FIRST_FLUSH_TIMEOUT_S = 10.0

#: After a failed write, Rerun's file writer may still write (the rest of its buffer, its
#: footer) once the cut back frees space: at its old offset, past the cut, which leaves a
#: hole and a corrupt file. So at close the cut is repeated until the file has kept its
#: cut size this long, s (at most CUT_SETTLE_MAX_S).
CUT_SETTLE_S = 0.2
CUT_SETTLE_MAX_S = 3.0

#: Memory the live gRPC server keeps for viewers that join late (oldest dropped first).
GRPC_MEMORY_LIMIT = "512MiB"

#: One scalar series: entity path, stats column(s) (one per scalar of a row), display
#: name(s), drawn as points (discrete values) instead of lines.
SERIES: tuple[tuple[str, tuple[str, ...], tuple[str, ...], bool], ...] = (
    ("/plot/y", ("y_v",), ("y (gap sensor), V",), False),
    ("/plot/r", ("r_v",), ("r (reference), V",), False),
    ("/plot/ydot", ("ydot_v_per_s",), ("estimated speed, V/s",), False),
    ("/plot/d", ("d_v",), ("estimated input disturbance, V",), False),
    ("/plot/u_cmd", ("u_cmd_v",), ("u commanded, V",), False),
    ("/plot/u", ("u_v",), ("u applied, V",), False),
    ("/plot/du", ("du_v",), ("du applied, V",), False),
    ("/plot/du_cmd", ("du_cmd_v",), ("du controller, V",), False),
    ("/timing/lateness_us", ("lateness_us",), ("wake lateness, us",), False),
    ("/timing/compute_us", ("compute_us",), ("cycle compute, us",), False),
    ("/timing/qp_us", ("qp_us",), ("QP solve, us",), False),
    ("/timing/phases_us", ("read_us", "estimate_us", "control_us", "write_us"),
     ("read, us", "estimate, us", "control, us", "write, us"), False),
    ("/timing/skipped", ("skipped",), ("skipped periods",), True),
    ("/qp/path", ("qp_path",), (f"QP path ({legend(PATH_CODES)})",), True),
    ("/qp/status", ("qp_status",), (f"QP status ({legend(STATUS_CODES)})",), True),
    ("/qp/iters", ("qp_iters",), ("QP iterations",), True),
    ("/qp/slack_v", ("slack_v",), ("output slack, V",), False),
    ("/qp/miss", ("miss",), (f"deadline reason ({legend(REASON_NAMES)})",), True),
    ("/state", ("state",), (f"supervisor state ({legend(STATE_NAMES)})",), True),
)

#: Entity path -> stats column(s) of its scalars, for readers of recordings.
SERIES_COLUMNS: dict[str, tuple[str, ...]] = {e: c for e, c, _, _ in SERIES}

#: The stats columns a drain copies, in the order of the rows of a block.
BLOCK_COLUMNS: tuple[str, ...] = ("cycle", "t_s", *dict.fromkeys(
    c for _, cs, _, _ in SERIES for c in cs))

#: Line colours (RGB) and widths (UI points) of the main series; the browser test looks for
#: these colours on screen. The applied voltage is drawn wider under the commanded one.
STYLE: dict[str, tuple[list[tuple[int, int, int]], list[float]]] = {
    "/plot/y": ([(31, 119, 180)], [2.5]), "/plot/r": ([(214, 39, 40)], [1.5]),
    "/plot/u_cmd": ([(255, 127, 14)], [1.5]), "/plot/u": ([(44, 160, 44)], [3.5]),
    "/plot/u_limits": ([(127, 127, 127), (127, 127, 127)], [1.0, 1.0]),
    "/timing/lateness_us": ([(148, 103, 189)], [1.5]),
    "/timing/compute_us": ([(140, 86, 75)], [1.5]),
    "/timing/qp_us": ([(227, 119, 194)], [1.5]),
}

#: Event kind -> TextLog level (the one table: :data:`maglev_rt.control.codes.EVENT_LEVELS`).
LEVELS = EVENT_LEVELS

#: Colour (RGB) of each supervisor state's named series ``/state/<name>`` (points at the
#: state's code in the cycles it held), of the envelope lines (``/plot/envelope``) and of
#: the period and budget lines (``/timing/budgets_us``); the browser test looks for them.
STATE_COLORS = ((188, 189, 34), (23, 190, 207), (0, 210, 90), (80, 80, 255), (255, 160, 0),
                (230, 0, 120))
ENVELOPE_COLOR = (255, 230, 0)
BUDGET_COLORS = ((230, 230, 230), (170, 170, 170), (110, 110, 110))

#: View names of the default blueprint (the browser test waits for the first five).
BLUEPRINT_VIEWS = ("Gap vs reference", "Coil voltage", "Timing", "Solver path", "Slack",
                   "Status", "State", "Events")


def _margin(lo: float, hi: float, frac: float = 0.1) -> tuple[float, float]:
    pad = frac * (hi - lo)
    return lo - pad, hi + pad


def axis_ranges(spec: WriterSpec) -> dict[str, tuple[float, float]]:
    """The fixed y range of each time-series view of :func:`default_blueprint`: the gap
    spans the envelope, the coil its limits (each with a 10 % margin), timing 0 to 1.2
    periods, the state panel every state's code."""
    return {"Gap vs reference": _margin(*spec.envelope_v),
            "Coil voltage": _margin(*spec.u_limits_v),
            "Timing": (0.0, 1.2 * spec.period_s * 1e6),
            "State": (-0.5, len(STATE_NAMES) - 0.5)}


def default_blueprint(spec: WriterSpec) -> Any:
    """The layout shipped with every recording: gap vs reference with the envelope, coil
    voltage with its limits, timing with the period and budgets (fixed axes:
    :func:`axis_ranges`), solver path and slack; the state's name and a fault's reason
    (``/status``), the state by name, events; speed, phases, state code, config and model
    in tabs."""
    import rerun.blueprint as rrb

    ax = {k: rrb.ScalarAxis(range=v, zoom_lock=False) for k, v in axis_ranges(spec).items()}
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(name="Gap vs reference", origin="/plot",
                                   contents=["/plot/y", "/plot/r", "/plot/envelope"],
                                   axis_y=ax["Gap vs reference"]),
                rrb.TimeSeriesView(name="Coil voltage", origin="/plot",
                                   contents=["/plot/u_cmd", "/plot/u", "/plot/u_limits"],
                                   axis_y=ax["Coil voltage"]),
                rrb.TimeSeriesView(name="Timing", origin="/timing",
                                   contents=["/timing/lateness_us", "/timing/compute_us",
                                             "/timing/qp_us", "/timing/budgets_us"],
                                   axis_y=ax["Timing"]),
                rrb.Horizontal(
                    rrb.TimeSeriesView(name="Solver path", origin="/qp",
                                       contents=["/qp/path", "/qp/iters", "/qp/miss"]),
                    rrb.TimeSeriesView(name="Slack", origin="/qp", contents=["/qp/slack_v"]),
                ),
                row_shares=[3, 3, 2, 2],
            ),
            rrb.Vertical(
                rrb.TextDocumentView(name="Status", origin="/status"),
                rrb.TimeSeriesView(name="State", origin="/state",
                                   contents=[f"/state/{n}" for n in STATE_NAMES],
                                   axis_y=ax["State"]),
                rrb.TextLogView(name="Events", origin="/events"),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="State code", origin="/",
                                       contents=["/state", "/qp/misses",
                                                 "/telemetry/dropped_rows"]),
                    rrb.TimeSeriesView(name="Speed and moves", origin="/plot",
                                       contents=["/plot/ydot", "/plot/du", "/plot/du_cmd",
                                                 "/plot/d"]),
                    rrb.TimeSeriesView(name="Cycle phases", origin="/timing",
                                       contents=["/timing/phases_us", "/timing/skipped"]),
                    rrb.TextDocumentView(name="Config", origin="/config"),
                    rrb.TextDocumentView(name="Model", origin="/model"),
                ),
                row_shares=[2, 2, 3, 3],
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="t", state="collapsed"),
    )


def status_text(state: str, fault: str = "") -> str:
    """The ``/status`` banner (markdown): the state's name, big; after a fault, the fault
    and its reason above it."""
    if fault:
        return f"# FAULT: {fault}\n\nstate: **{state}**\n"
    return f"# {state}\n"


def live_url(bind_ip: str, port: int) -> str:
    """The URL a viewer connects to: ``rerun+http://127.0.0.1:PORT/proxy``."""
    host = f"[{bind_ip}]" if ":" in bind_ip else bind_ip
    return f"rerun+http://{host}:{port}/proxy"


def free_port(bind_ip: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``bind_ip`` right now."""
    import socket

    with socket.socket() as s:
        s.bind((bind_ip, 0))
        return int(s.getsockname()[1])


def event_text(kind: str, state_from: str, state_to: str, reason: str) -> str:
    """The ``/events`` text of a supervisor event: ``[kind] from -> to: reason``."""
    if state_from == state_to:
        return f"[{kind}] ({state_to}) {reason}"
    return f"[{kind}] {state_from} -> {state_to}: {reason}"


@dataclass
class WriterSpec:
    """Everything the writer needs (picklable: it is sent to the child process).

    Attributes
    ----------
    recording_id : Rerun recording id.
    recording_name : shown in the viewer's recording list.
    record_path : ``.rrd`` path or ``None``.
    grpc : serve the live view; ``bind_ip``, ``grpc_port`` where.
    connect_url : also stream to this viewer (``""``: none).
    config_toml : the effective configuration.
    u_limits_v : (u_min, u_max) of the coil voltage, V.
    max_file_bytes, rotate_s : start the next numbered file of the recording at this size
        or after this long (0: no limit); see :mod:`maglev_rt.services.rrd_files`.
    keep_files : at most this many ``.rrd`` files in the recording's directory (0: all).
    lower_priority : the child lowers itself to nice :data:`WRITER_NICE` once set up (real time);
        in virtual time it keeps its priority (the loop waits for it).
    envelope_v : (y_min, y_max) of the safety envelope, V (the gap panel's lines and axis).
    period_s : the loop's period, s; ``budget_fractions`` its compute and QP budgets, as
        fractions of it (the timing panel's lines).
    """

    recording_id: str
    recording_name: str
    record_path: str | None
    grpc: bool
    bind_ip: str
    grpc_port: int
    connect_url: str
    config_toml: str
    u_limits_v: tuple[float, float]
    max_file_bytes: int
    rotate_s: float
    keep_files: int
    lower_priority: bool
    envelope_v: tuple[float, float] = (-2.0, 2.0)
    period_s: float = 0.005
    budget_fractions: tuple[float, float] = (0.6, 0.4)


class RerunWriter:
    """One recording stream and its sinks; turns ring rows into Rerun chunks.

    Parameters
    ----------
    spec : what to open and the static data.
    yield_gil : ``time.sleep(0)`` after every Rerun call (when running in the daemon's own
        process: a waiting control thread then gets the GIL between calls).

    With a size or time limit on the file (``spec.max_file_bytes``, ``spec.rotate_s``)
    the file has its own recording stream (same application and recording id), replaced
    by a fresh one on the next numbered file at each split; the live sinks keep theirs, so
    viewers never notice a split.

    Attributes
    ----------
    rows_sent : rows handed to Rerun.
    rows_recorded : rows known to be in the ``.rrd`` file (``None`` without a file): after
        every batch the stream is flushed and the file's size noted. A new file is
        flushed once its header, blueprint and static data are logged, before any row,
        so a readable prefix exists from the start. When a write fails (disk full), the
        file is cut back to the last size that held whole messages (never below that
        prefix: it stays readable, with the static data and every row recorded), the
        rows after it are ``rows_lost``, and so is every later row. A file that could not
        even take its prefix is removed (nothing readable would be left).
    errors : Rerun calls that raised (the writer carries on); ``last_error`` the last one.
    send_columns : the send function (to every stream); tests may wrap it.
    files : the recording's files so far, in part order.
    """

    def __init__(self, spec: WriterSpec, yield_gil: bool = False) -> None:
        import rerun as rr

        self.spec = spec
        self.yield_gil = yield_gil
        self.rows_sent = 0
        self.errors = 0
        self.last_error = ""
        self.rows_recorded: int | None = None if spec.record_path is None else 0
        self.rows_lost = 0
        self._file_ok = spec.record_path is not None
        self._good_size = 0
        self._reports: list[tuple[Any, ...]] = []
        self._model: tuple[str, dict[str, NDArray]] | None = None  # ("model", ...) sets it
        self._misses = 0
        self._fault = ""  # the run's first fault's reason (the /status banner keeps it)
        self.files: list[str] = []
        self.rotating = spec.record_path is not None and (spec.max_file_bytes > 0
                                                          or spec.rotate_s > 0)
        sinks: list[Any] = []
        if spec.record_path is not None and not self.rotating:
            from maglev_rt.services.rrd_files import prune

            sinks.append(rr.FileSink(spec.record_path))
            self.files.append(spec.record_path)
            prune(os.path.dirname(spec.record_path) or ".", spec.keep_files,
                  protect=[spec.record_path])
        if spec.grpc:
            sinks.append(rr.GrpcServerSink(bind_ip=spec.bind_ip, port=spec.grpc_port,
                                           server_memory_limit=GRPC_MEMORY_LIMIT))
        if spec.connect_url:
            sinks.append(rr.GrpcSink(spec.connect_url))
        self.rec: Any = None
        self.file_rec: Any = None
        self._part_t0 = time.monotonic()
        if sinks or not self.rotating:
            self.rec = self._stream(sinks)
        self.send_columns: Callable[..., None] = self._send_all
        if self.rotating:
            assert spec.record_path is not None
            self._open_part(spec.record_path)
        elif spec.record_path is not None:
            self._flush_file(FIRST_FLUSH_TIMEOUT_S)

    def _stream(self, sinks: list[Any]) -> Any:
        """A recording stream on ``sinks`` with the blueprint and the static data."""
        import rerun as rr

        rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.spec.recording_id)
        if sinks:
            rec.set_sinks(*sinks, default_blueprint=default_blueprint(self.spec))
        rec.send_recording_name(self.spec.recording_name)
        self._log_static(rec)
        return rec

    def _open_part(self, path: str) -> None:
        import rerun as rr

        from maglev_rt.services.rrd_files import prune

        self.files.append(path)
        self._good_size = 0
        self.file_rec = self._stream([rr.FileSink(path)])
        self._part_t0 = time.monotonic()
        prune(os.path.dirname(path) or ".", self.spec.keep_files, protect=[path])
        self._flush_file(FIRST_FLUSH_TIMEOUT_S)

    def _flush_file(self, timeout_s: float, t_s: float = 0.0, cycle: int = 0) -> None:
        """Flush the current file and note its size (a new file's header, blueprint and
        static data before any row: the readable prefix a failed write cuts back to), or
        account for a failed write (see the class)."""
        path = self.files[-1]
        try:
            (self.file_rec if self.file_rec is not None else self.rec).flush(
                timeout_sec=timeout_s)
            self._good_size = os.path.getsize(path)
            self.rows_recorded = self.rows_sent
        except Exception as e:
            if "shut down" in str(e) or _disk_full(path):  # the file sink is dead
                self._file_failed(path, e, t_s, cycle)
            else:  # slow, not failed: the next batch's flush tries again
                self.errors += 1
                self.last_error = f"flush: {e}"

    def _send_all(self, entity: str, indexes: list[Any], columns: Any) -> None:
        for rec in (self.rec, self.file_rec):
            if rec is not None and (rec is not self.file_rec or self._file_ok):
                rec.send_columns(entity, indexes=indexes, columns=columns)

    def _maybe_split(self) -> None:
        """Start the next numbered file when the current one is full or old enough."""
        spec = self.spec
        if not self.rotating or self.file_rec is None or not self._file_ok:
            return  # a dead file is never flushed again (see FLUSH_TIMEOUT_S)
        cur = self.files[-1]
        try:
            size = os.path.getsize(cur)
        except OSError:
            size = 0
        full = spec.max_file_bytes > 0 and size >= spec.max_file_bytes
        old = spec.rotate_s > 0 and time.monotonic() - self._part_t0 >= spec.rotate_s
        if not (full or old):
            return
        from maglev_rt.services.rrd_files import part_path

        try:
            self.file_rec.flush(timeout_sec=30.0)
        except Exception as e:
            self.errors += 1
            self.last_error = f"flush {cur}: {e}"
        self.file_rec.disconnect()
        assert spec.record_path is not None
        self._open_part(str(part_path(spec.record_path, len(self.files) + 1)))

    def _send(self, entity: str, indexes: list[Any], columns: Any) -> None:
        try:
            self.send_columns(entity, indexes=indexes, columns=columns)
        except Exception as e:  # a failing sink must not kill the writer
            self.errors += 1
            self.last_error = f"{entity}: {e}"
        if self.yield_gil:  # in the daemon's process: let a waiting control thread run
            time.sleep(0)

    @staticmethod
    def _index(t_s: NDArray, cycle: NDArray) -> list[Any]:
        import rerun as rr

        t_ns = np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype("timedelta64[ns]")
        seq = np.asarray(cycle).astype(np.int64)
        return [rr.TimeColumn("t", duration=t_ns), rr.TimeColumn("cycle", sequence=seq)]

    def write_rows(self, block: NDArray) -> None:
        """Send consecutive ring rows: one ``send_columns`` per entity.

        ``block`` is a ``(len(BLOCK_COLUMNS), rows)`` float64 array, one row per column of
        :data:`BLOCK_COLUMNS` (``cycle`` and ``t_s`` first).
        """
        import rerun as rr

        n = block.shape[1]
        if n == 0:
            return
        cols = dict(zip(BLOCK_COLUMNS, block, strict=True))
        idx = self._index(cols["t_s"], cols["cycle"])
        for entity, names, _, _ in SERIES:
            v = cols[names[0]] if len(names) == 1 else np.stack([cols[c] for c in names], axis=1)
            self._send(entity, idx, rr.Scalars.columns(scalars=np.ascontiguousarray(v)))
        lim = np.empty((n, 2))
        lim[:, 0], lim[:, 1] = self.spec.u_limits_v
        self._send("/plot/u_limits", idx, rr.Scalars.columns(scalars=lim))
        # the envelope and the period and budgets: constant lines, two points per batch
        ends = [0, n - 1] if n > 1 else [0]
        edx = self._index(cols["t_s"][ends], cols["cycle"][ends])
        env = np.tile(np.asarray(self.spec.envelope_v, dtype=np.float64), (len(ends), 1))
        self._send("/plot/envelope", edx, rr.Scalars.columns(scalars=env))
        p_us = self.spec.period_s * 1e6
        bud = np.tile([p_us, *(f * p_us for f in self.spec.budget_fractions)], (len(ends), 1))
        self._send("/timing/budgets_us", edx, rr.Scalars.columns(scalars=bud))
        state = cols["state"]
        for code, name in enumerate(STATE_NAMES):  # each state by name: points where it held
            m = state == code
            if np.any(m):
                self._send(f"/state/{name}", self._index(cols["t_s"][m], cols["cycle"][m]),
                           rr.Scalars.columns(scalars=state[m]))
        misses = self._misses + np.cumsum(cols["miss"] != 0)
        self._misses = int(misses[-1])
        self._send("/qp/misses", idx, rr.Scalars.columns(scalars=misses.astype(np.float64)))
        self.rows_sent += n
        if self.file_failed:
            self.rows_lost += n
        elif self._file_ok:
            self._flush_file(FLUSH_TIMEOUT_S, float(cols["t_s"][-1]), int(cols["cycle"][-1]))
        self._maybe_split()

    def _file_failed(self, path: str, err: BaseException, t_s: float, cycle: int) -> None:
        """A write to the recording failed: cut the file back to its last complete write
        (or remove it if it never held a readable prefix), count and report the loss."""
        self._file_ok = False
        cut_back(path, self._good_size)
        if self._good_size > 0:
            what = (f"file cut back to its last complete write ({self._good_size} bytes, "
                    f"{self.rows_recorded} rows)")
        else:
            what = "file removed (not even its header and static data could be written)"
        new = self.rows_sent - (self.rows_recorded or 0)
        self.rows_lost += new
        reason = (f"recording {path} stopped: write failed ({_disk_text(path, err)}); "
                  f"{what}; later rows are lost")
        self.last_error = reason
        self._reports.append(("lost", new, reason, path, self._good_size))
        import rerun as rr

        idx = self._index(np.array([t_s]), np.array([cycle]))
        self._send("/events", idx, rr.TextLog.columns(text=[f"[telemetry] {reason}"],
                                                      level=["ERROR"]))

    def _settle_cut(self) -> None:
        """Repeat the cut until the file keeps its size (see :data:`CUT_SETTLE_S`)."""
        if self._good_size <= 0:
            return  # removed: whatever Rerun still writes goes to the unlinked file
        path = self.files[-1]
        t_end = time.monotonic() + CUT_SETTLE_MAX_S
        still_since = time.monotonic()
        while (now := time.monotonic()) < t_end:
            try:
                size = os.path.getsize(path)
            except OSError:
                return
            if size > self._good_size:
                cut_back(path, self._good_size)
                still_since = now
            elif now - still_since >= CUT_SETTLE_S:
                return
            time.sleep(0.01)

    def take_reports(self) -> list[tuple[Any, ...]]:
        """Loss reports since the last call (``("lost", rows, reason, path, cut_bytes)``:
        ``cut_bytes`` is the size the file was cut back to, 0 when it was removed)."""
        out, self._reports = self._reports, []
        return out

    def report(self, kind: str) -> tuple[Any, ...]:
        """``(kind, rows_sent, errors, last_error, rows_recorded, rows_lost, files)``."""
        return (kind, self.rows_sent, self.errors, self.last_error, self.rows_recorded,
                self.rows_lost, list(self.files))

    def write_events(self, events: list[tuple[int, float, str, str, str, str]]) -> None:
        """Send supervisor events ``(cycle, t_s, kind, from, to, reason)`` to ``/events``."""
        import rerun as rr

        if not events:
            return
        idx = self._index(np.array([e[1] for e in events]), np.array([e[0] for e in events]))
        banner = [(k, e) for k, e in enumerate(events) if e[2] in ("state", "fault", "stop")]
        if banner:
            docs = []
            for _, e in banner:
                if e[2] == "fault" and not self._fault:
                    self._fault = e[5].removeprefix("fault: ")
                docs.append(status_text(e[4], self._fault))
            sel = [k for k, _ in banner]
            self._send("/status", self._index(np.array([events[k][1] for k in sel]),
                                              np.array([events[k][0] for k in sel])),
                       rr.TextDocument.columns(text=docs, media_type=["text/markdown"] * len(docs)))
        self._send("/events", idx, rr.TextLog.columns(
            text=[event_text(*e[2:]) for e in events],
            level=[LEVELS.get(e[2], "INFO") for e in events]))

    def write_dropped(self, cycle: int, t_s: float, total: int) -> None:
        """A point of ``/telemetry/dropped_rows`` (the warning in ``/events`` comes with the
        events: :mod:`maglev_rt.services.audit`)."""
        import rerun as rr

        idx = self._index(np.array([t_s]), np.array([cycle]))
        self._send("/telemetry/dropped_rows", idx, rr.Scalars.columns(scalars=[float(total)]))

    def close(self, timeout_s: float = 30.0) -> None:
        """Flush and close every sink (the ``.rrd`` gets its footer; the server stops). A
        file whose write failed is only cut back, once more, to its last complete write."""
        if self.file_failed:
            self._settle_cut()
        for rec in (self.file_rec, self.rec):
            if rec is None:
                continue
            if not self._file_ok and (rec is self.file_rec or self.file_rec is None):
                continue  # see FLUSH_TIMEOUT_S: flushing or disconnecting a dead file may hang
            try:
                rec.flush(timeout_sec=timeout_s)
            except Exception as e:
                self.errors += 1
                self.last_error = f"flush: {e}"
            rec.disconnect()

    @property
    def file_failed(self) -> bool:
        """A recording write failed (the stream must not be disconnected: it may hang)."""
        return self.spec.record_path is not None and not self._file_ok

    def apply(self, msg: tuple[Any, ...]) -> None:
        """Carry out one message of the daemon (``rows``, ``events``, ``dropped``,
        ``model``; the protocol below), in the child or in a thread of the daemon."""
        handlers: dict[str, Callable[..., None]] = {
            "rows": self.write_rows, "events": self.write_events,
            "dropped": self.write_dropped, "model": self.log_model}
        handler = handlers.get(msg[0])
        if handler is not None:
            handler(*msg[1:])

    def log_model(self, doc: str, matrices: dict[str, NDArray]) -> None:
        """The prediction model (markdown) and its matrices, static under ``/model`` (also
        in every later part of a split recording)."""
        self._model = (doc, matrices)
        for rec in (self.rec, self.file_rec):
            if rec is not None:
                self._log_model(rec)

    def _log_model(self, rec: Any) -> None:
        import rerun as rr

        if self._model is None:
            return
        doc, matrices = self._model
        rec.log("/model", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True)
        for k, v in matrices.items():
            rec.log(f"/model/{k}", rr.Tensor(np.atleast_2d(np.asarray(v, dtype=np.float64))),
                    static=True)

    def _log_static(self, rec: Any) -> None:
        import rerun as rr

        spec = self.spec
        md = rr.MediaType.MARKDOWN
        rec.log("/config", rr.TextDocument(f"```toml\n{spec.config_toml}```\n", media_type=md),
                static=True)
        self._log_model(rec)
        for entity, _, names, points in SERIES:
            if points:
                style: Any = rr.SeriesPoints(names=list(names), marker_sizes=[2.0] * len(names))
            elif entity in STYLE:
                colors, widths = STYLE[entity]
                style = rr.SeriesLines(names=list(names), colors=colors, widths=widths)
            else:
                style = rr.SeriesLines(names=list(names))
            rec.log(entity, style, static=True)
        colors, widths = STYLE["/plot/u_limits"]
        rec.log("/plot/u_limits", rr.SeriesLines(names=["u_min, V", "u_max, V"], colors=colors,
                                                 widths=widths), static=True)
        rec.log("/plot/envelope", rr.SeriesLines(
            names=["y_min (envelope), V", "y_max (envelope), V"], colors=[ENVELOPE_COLOR] * 2,
            widths=[1.5, 1.5]), static=True)
        rec.log("/timing/budgets_us", rr.SeriesLines(
            names=["period, us", "compute budget, us", "QP budget, us"],
            colors=list(BUDGET_COLORS), widths=[1.5, 1.0, 1.0]), static=True)
        for name, color in zip(STATE_NAMES, STATE_COLORS, strict=True):
            rec.log(f"/state/{name}", rr.SeriesPoints(names=[name], colors=[color],
                                                      marker_sizes=[3.0]), static=True)
        rec.log("/qp/misses", rr.SeriesLines(names=["cycles with a miss"]), static=True)
        rec.log("/telemetry/dropped_rows", rr.SeriesPoints(names=["telemetry rows dropped"]),
                static=True)


def _disk_full(path: str) -> bool:
    """Less than 1 MiB free on the device of ``path`` (or it cannot be asked)."""
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(path)))
    except OSError:
        return True
    return st.f_bavail * st.f_frsize < (1 << 20)


def cut_back(path: str, size: int) -> None:
    """Cut a recording whose write failed back to ``size`` bytes, its last complete write
    (only if it is longer), or remove it when ``size`` is 0 (it never held a readable
    prefix). Best effort: a file already gone is left so."""
    with contextlib.suppress(OSError):
        if size <= 0:
            os.unlink(path)
        elif os.path.getsize(path) > size:
            os.truncate(path, size)


def _disk_text(path: str, err: BaseException) -> str:
    """Why a write failed, as the user needs it (Rerun only says its writer died)."""
    if _disk_full(path):
        return f"no space left on the device of {os.path.dirname(os.path.abspath(path))}"
    return str(err)


# ------------------------------------------------------------------ child process
# Frames on the pipes: 4-byte little-endian length, then a pickle of a tuple whose first
# element names the message. Parent -> child: ("spec", WriterSpec), ("rows", block),
# ("events", [...]), ("dropped", cycle, t_s, total), ("model", doc, matrices),
# ("close", timeout_s).
# Child -> parent: ("ready",), ("error", text), ("lost", rows, reason, path, cut_bytes) (a
# recording write failed; the file was cut back to cut_bytes), ("closed", rows_sent,
# errors, last_error, rows_recorded, rows_lost, files).

_LEN = struct.Struct("<I")


def write_frame(fd: int, msg: tuple[Any, ...], deadline: float | None = None) -> None:
    """Write one frame (blocks while the pipe is full; the GIL is released meanwhile).

    With ``deadline`` (``time.monotonic()`` seconds) it waits at most until then
    (:class:`TimeoutError`).
    """
    data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
    buf = memoryview(_LEN.pack(len(data)) + data)
    while buf:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([], [fd], [], left)[1]:
                raise TimeoutError("the writer process does not read its input")
            n = os.write(fd, buf[:select.PIPE_BUF])
        else:
            n = os.write(fd, buf)
        buf = buf[n:]


def read_frame(f: BinaryIO) -> tuple[Any, ...] | None:
    """Read one frame; ``None`` at end of file."""
    head = f.read(_LEN.size)
    if len(head) < _LEN.size:
        return None
    (n,) = _LEN.unpack(head)
    data = f.read(n)
    if len(data) < n:
        return None
    msg = pickle.loads(data)
    assert isinstance(msg, tuple)
    return msg


#: The writer's nice value on the real clock (not ``SCHED_IDLE``, which runs only on an
#: otherwise idle CPU; see ``docs/measurements.md``). The control thread runs under
#: SCHED_FIFO where permitted and preempts any nice value.
WRITER_NICE = 10


def child_main() -> int:
    """The writer process; the daemon starts it as ``python -I -c BOOT ROOT --reply-fd N``
    (:func:`maglev_rt.services.telemetry.child_command`).

    Reads frames on stdin, answers on file descriptor N (stdout stays free for whatever a
    library prints). Sets up its sinks at normal priority, then lowers itself to nice
    :data:`WRITER_NICE` (its own thread only: Rerun's threads, started while the sinks are
    set up, keep theirs; not in virtual time) and answers
    ``ready``, so a busy machine cannot starve its start-up. Reports a failed recording write
    at once (``("lost", rows, reason, path, cut_bytes)``). SIGINT, SIGTERM and SIGHUP are
    ignored (a Ctrl-C or a closed terminal reaches the whole process group: it must not
    lose the end of the recording while the daemon lands): the child ends on ``close`` or
    when the daemon's end of the pipe closes, always flushing first.
    """
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    args = sys.argv[1:]
    if len(args) != 2 or args[0] != "--reply-fd":
        print("usage: python -m maglev_rt.services.telemetry_writer --reply-fd N", file=sys.stderr)
        return 2
    inp, out = sys.stdin.buffer, int(args[1])
    first = read_frame(inp)
    if first is None or first[0] != "spec":
        return 2
    try:
        w = RerunWriter(first[1])
    except Exception as e:
        write_frame(out, ("error", f"{type(e).__name__}: {e}"))
        return 1
    if w.spec.lower_priority:  # before "ready": the daemon's restore always comes after it
        with contextlib.suppress(OSError):  # best effort; Linux: the calling thread only
            os.setpriority(os.PRIO_PROCESS, 0, WRITER_NICE)
    write_frame(out, ("ready",))
    timeout_s = 30.0
    while True:
        msg = read_frame(inp)
        if msg is None:
            break
        if msg[0] == "close":
            timeout_s = float(msg[1])
            break
        w.apply(msg)
        for report in w.take_reports():  # a failed recording write, at once
            with contextlib.suppress(OSError):
                write_frame(out, report)
    w.close(timeout_s)
    with contextlib.suppress(OSError):
        write_frame(out, w.report("closed"))
    if w.file_failed:  # Rerun's shutdown would try to flush the dead file sink, and hang
        sys.stderr.flush()
        os._exit(0)
    return 0


if __name__ == "__main__":
    sys.exit(child_main())
