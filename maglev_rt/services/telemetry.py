"""Telemetry: the per-cycle statistics ring drained to Rerun, off the control thread.

The control thread does nothing for telemetry beyond publishing its row in the
:class:`~maglev_rt.runtime.stats.CycleStats` ring (``count``). A drain thread
(:class:`Telemetry`) wakes every ``telemetry.drain_interval_s`` and copies rows ``[sent,
count)``; rows that left the last ``telemetry.ring_capacity`` unsent are dropped and
counted (the real clock is never slowed), and so is a row overwritten while it was copied
(a seqlock-style re-read of ``count``: never sent torn). In virtual time telemetry is a
registered reader of the ring (:meth:`~maglev_rt.runtime.stats.CycleStats.add_reader`) and
the loop waits for it: nothing is dropped. Start-up, priorities and loss as the user sees
them: README.md, "Watching it live, and recordings". :meth:`Telemetry.open` (before the
device opens) starts the writer and waits for its ``ready`` at most
``telemetry.writer_start_timeout_s``; :meth:`Telemetry.attach` sends the session's model
and starts the drain thread.

Where the Rerun calls run (``mode``): ``"process"`` (default) pickles each drain's rows into
a pipe to a child process (:func:`maglev_rt.services.telemetry_writer.child_main`) that owns
the recording stream and its sinks; when it is slow the pipe fills, the drain thread blocks
in ``os.write`` (GIL released) and rows age out of the ring. ``"thread"`` calls
``rr.send_columns`` on the drain thread, where the Rerun SDK holds the daemon's GIL long
enough to delay the control thread's wake-ups (``docs/measurements.md``).

The module is one piece (over 450 lines) because the drain thread, its two transports and
the loss accounting share one set of counters (``sent + dropped == cycles``, ``recorded +
lost == sent``) whose invariant would be spread over several files if split.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import select
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from maglev_rt.services.audit import append_event
from maglev_rt.services.telemetry_writer import (
    BLOCK_COLUMNS,
    RerunWriter,
    WriterSpec,
    cut_back,
    free_port,
    live_url,
    read_frame,
    write_frame,
)
from maglev_rt.services.viewer import quiet_env

MODES = ("process", "thread")
#: :meth:`Telemetry.close` takes at most this long, s, whatever the writer does (stalled,
#: stopped, dead), plus :data:`KILL_WAIT_S` when it has to kill it; its normal close (the
#: ring's backlog sent, the sinks flushed) takes milliseconds.
CLOSE_TIMEOUT_S = 5.0
KILL_WAIT_S = 1.0
#: The recording streams of ``mode="thread"`` writers whose file write failed, kept for the
#: life of the process: a collected stream runs Rerun's sweep of orphaned recordings, which
#: can wait for a dead file sink's thread forever, on whatever thread the garbage collector
#: happens to run (the control thread included; seen once in the test suite). The
#: ``"process"`` writer's child exits instead (see ``telemetry_writer.child_main``).
_DEAD_STREAMS: list[Any] = []


class TelemetryError(RuntimeError):
    """Telemetry could not start (the live-view port is taken, the writer did not start)."""


def default_record_path(record_dir: str | Path, start: _dt.datetime) -> Path:
    """``record_dir/<YYYYmmdd-HHMMSS>.rrd`` (``-2``, ``-3``, ... when taken)."""
    d = Path(record_dir)
    stem = start.strftime("%Y%m%d-%H%M%S")
    p = d / f"{stem}.rrd"
    k = 2
    while p.exists():
        p = d / f"{stem}-{k}.rrd"
        k += 1
    return p


def check_port_free(bind_ip: str, port: int) -> None:
    """Raise :class:`TelemetryError` if ``bind_ip:port`` cannot be bound (the Rerun server
    would only log an error from its own thread and serve nothing)."""
    fam = socket.AF_INET6 if ":" in bind_ip else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind_ip, port))
        except OSError as e:
            raise TelemetryError(
                f"live view: cannot listen on {bind_ip}:{port} ({e.strerror}); another daemon "
                "or viewer may hold it: set telemetry.grpc_port to another port (0 picks a "
                "free one), or telemetry.grpc = false"
            ) from e


def _matrix_md(name: str, a: NDArray) -> str:
    rows = "\n".join("    " + "  ".join(f"{v: .6g}" for v in r) for r in np.atleast_2d(a))
    return f"**{name}** {a.shape}:\n\n{rows}\n"


def model_static(session: Any) -> tuple[str, dict[str, NDArray]]:
    """The session's prediction model as markdown, and its matrices (``/model``)."""
    m, c = session.model, session.controller
    mats = {"ad": m.ad, "bd": m.bd, "cd": m.cd, "p_a": c.p_a, "q_a": c.q_a}
    doc = (f"# Prediction model ({m.choice})\n\nOperating point y_bar = {m.y_bar_v:g} V, "
           f"u_bar = {m.u_bar_v:.6g} V; period {m.period_s * 1e3:g} ms. In deviations from "
           "it: x[k+1] = ad x[k] + bd u[k], y[k] = cd x[k].\n\n"
           + "\n".join(_matrix_md(k, np.asarray(mats[k])) for k in ("ad", "bd", "cd"))
           + "\nThe condensed prediction matrices p_a, q_a are under /model/p_a, /model/q_a.\n")
    pts = getattr(c, "points_v", None)
    if pts is not None:  # controller.model = "scheduled"
        doc += (f"\nScheduled: a bank of {len(pts)} derived models at y = "
                + ", ".join(f"{float(y):g}" for y in pts) + " V; the one nearest the "
                + ("measured gap" if getattr(c, "by_measured", False) else "reference")
                + " predicts. The matrices above are the one at y_bar.\n")
    return doc, {k: np.array(v, dtype=np.float64) for k, v in mats.items()}


def _copy_block(col: dict[str, NDArray], capacity: int, lo: int, stop: int) -> NDArray:
    """Rows ``lo <= i < stop`` (fewer than ``capacity``) of :data:`BLOCK_COLUMNS` as one
    ``(columns, rows)`` float64 array: one copy per column, no temporaries."""
    n = stop - lo
    out = np.empty((len(BLOCK_COLUMNS), n))
    i, j = lo % capacity, stop % capacity
    for k, name in enumerate(BLOCK_COLUMNS):
        a = col[name]
        if i < j or j == 0:
            out[k] = a[i:i + n]
        else:
            m = capacity - i
            out[k, :m] = a[i:]
            out[k, m:] = a[:j]
    return out


class _ThreadTransport:
    """The writer on the drain thread (``mode="thread"``)."""

    def __init__(self, spec: WriterSpec) -> None:
        self.spec = spec
        self.writer: RerunWriter | None = None
        self.pid = os.getpid()

    def handshake(self, timeout_s: float, cancel: Callable[[], bool]) -> None:
        self.writer = RerunWriter(self.spec, yield_gil=True)

    def send(self, msg: tuple[Any, ...]) -> None:
        assert self.writer is not None
        self.writer.apply(msg)

    def poll(self) -> list[tuple[Any, ...]]:
        w = self.writer
        return [] if w is None else w.take_reports()

    def close(self, timeout_s: float) -> list[tuple[Any, ...]]:
        """Close the writer; its last reports, ``"closed"`` last."""
        w = self.writer
        if w is None:
            raise TelemetryError("telemetry writer never started")
        w.close(timeout_s)
        self.kill()
        return [*w.take_reports(), w.report("closed")]

    def kill(self) -> None:
        """Park a failed file's streams (closed or given up on: never collected)."""
        w = self.writer
        if w is not None and w.file_failed:
            _DEAD_STREAMS.extend(r for r in (w.file_rec, w.rec)
                                 if r is not None and not any(r is d for d in _DEAD_STREAMS))


_CHILD_BOOT = ("import sys; sys.path.append(sys.argv.pop(1)); "
               "from maglev_rt.services.telemetry_writer import child_main; "
               "sys.exit(child_main())")


def child_command(module_boot: str, *args: str) -> list[str]:
    """``python -I -c BOOT ROOT ARGS...``: a child interpreter isolated from the working
    directory, the user site and ``PYTHON*`` variables, importing this ``maglev_rt`` (ROOT
    appended to ``sys.path``, after the standard library: nothing there can shadow it)."""
    root = str(Path(__file__).resolve().parents[2])
    return [sys.executable, "-I", "-c", module_boot, root, *args]


class _ProcessTransport:
    """The writer in a child process (``mode="process"``), fed through a pipe.

    The constructor only spawns the child; :meth:`handshake` (on the drain thread, while
    the loop already runs) sends the spec and waits for the child's ``ready``.
    """

    def __init__(self, spec: WriterSpec) -> None:
        r, w = os.pipe()
        try:
            # stdout -> our stderr: whatever a library prints cannot corrupt the frames
            # Rerun's own log (its Rust side) would announce the server a second time, under
            # a "localhost" URL: the daemon prints the one URL to use; only warnings pass
            # (unless RUST_LOG is set), uncoloured unless stderr is a terminal.
            self.proc = subprocess.Popen(
                child_command(_CHILD_BOOT, "--reply-fd", str(w)),
                stdin=subprocess.PIPE, stdout=2, pass_fds=(w,), close_fds=True,
                env=quiet_env())
        finally:
            os.close(w)
        self.spec = spec
        self.pid = self.proc.pid
        self._reply = os.fdopen(r, "rb", buffering=0)
        assert self.proc.stdin is not None
        self._fd = self.proc.stdin.fileno()
        self._pending: list[tuple[Any, ...]] = []

    def handshake(self, timeout_s: float, cancel: Callable[[], bool]) -> None:
        """Send the spec and wait for ``ready``, at most until ``cancel()`` (raises
        :class:`TelemetryError`)."""
        deadline = time.monotonic() + timeout_s
        try:
            write_frame(self._fd, ("spec", self.spec), deadline)
            msg = self._wait_reply(deadline, ("ready", "error"), cancel)
        except (OSError, TimeoutError) as e:
            self.kill()
            raise TelemetryError(f"telemetry writer process did not start: {e}") from e
        if msg is None or msg[0] != "ready":
            self.kill()
            why = msg[1] if msg is not None and msg[0] == "error" else "it exited"
            raise TelemetryError(f"telemetry writer process failed: {why}")

    def _wait_reply(self, deadline: float, kinds: tuple[str, ...],
                    cancel: Callable[[], bool] = bool) -> tuple[Any, ...] | None:
        """The next reply of one of ``kinds`` (reports met on the way are kept); looks at
        ``cancel()`` every 0.1 s."""
        while True:
            left = deadline - time.monotonic()
            ready, _, _ = select.select([self._reply], [], [], min(max(left, 0.0), 0.1))
            if not ready:
                if left <= 0.1 or cancel():
                    raise TimeoutError("no answer from the writer process in time")
                continue
            msg = read_frame(self._reply)
            if msg is None or msg[0] in kinds:
                return msg
            self._pending.append(msg)

    def poll(self) -> list[tuple[Any, ...]]:
        """Reports the child sent meanwhile (``("lost", ...)``), without waiting."""
        out, self._pending = self._pending, []
        while select.select([self._reply], [], [], 0.0)[0]:
            msg = read_frame(self._reply)
            if msg is None:
                break
            out.append(msg)
        return out

    def send(self, msg: tuple[Any, ...]) -> None:
        write_frame(self._fd, msg)

    def close(self, timeout_s: float) -> list[tuple[Any, ...]]:
        """Close the writer within ``timeout_s``; its last reports, ``"closed"`` last."""
        restore_priority(self.pid)  # the loop is over: let the writer finish at full speed
        deadline = time.monotonic() + timeout_s
        try:  # the writer's flush gets most of the time, its answer the rest
            write_frame(self._fd, ("close", 0.8 * timeout_s), deadline)
            msg = self._wait_reply(deadline, ("closed",))
        except (OSError, TimeoutError) as e:
            self.kill()
            raise TelemetryError(f"telemetry writer process did not close: {e}") from e
        finally:
            assert self.proc.stdin is not None
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            self.proc.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            self.kill()
        self._reply.close()
        if msg is None or msg[0] != "closed":
            raise TelemetryError("telemetry writer process ended without its report")
        return [*self._pending, msg]

    def kill(self) -> None:
        if self.proc.poll() is None:
            restore_priority(self.pid)  # a niced process on a busy machine dies slowly
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(KILL_WAIT_S)


def restore_priority(pid: int) -> None:
    """Put the writer back at the normal priority, every thread of it (best effort: the
    nice value goes back to 0 where permitted, i.e. as root or with ``RLIMIT_NICE``):
    after the loop there is no real time to protect, and the writer's backlog on a busy
    machine should go out before the drain thread's join times out."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        tids = [pid]
    for tid in tids:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, tid, 0)


class Telemetry:
    """Drains the statistics ring to Rerun (a drain thread, plus a writer process).

    Parameters
    ----------
    session : a :class:`~maglev_rt.runtime.session.Session` (``stats``, ``supervisor.events``,
        ``cfg``, ``model``, ``controller`` are read).
    record_path : the ``.rrd`` file (``None``: ``record_dir/<start time>.rrd`` when
        ``telemetry.record``; ``False``: no file, as ``--no-record``).
    grpc : serve the live view (default ``telemetry.grpc``).
    grpc_port : its port (default ``telemetry.grpc_port``).
    connect_url : also stream to this viewer (default ``telemetry.connect_url``).
    ring_capacity : rows that count as "in the ring" (default ``telemetry.ring_capacity``).
    drain_interval_s : drain period, s (default ``telemetry.drain_interval_s``).
    mode : ``"process"`` or ``"thread"`` (where the Rerun calls run; see the module doc).
    cancel : True when the writer's start is not worth waiting for any more (a stop).

    Attributes
    ----------
    sent_rows : rows handed to the writer (after :meth:`close`: rows the writer sent).
    dropped_rows : rows that never reached the writer: they left the ring unsent, or the
        writer did not start or died.
    lost_rows : rows the writer sent but the recording does not hold (a write error such
        as a full disk; the file is cut back to the last complete write and stays
        readable), or, after a writer that died or was killed, every row it never confirmed.
    drains : drains that sent rows.
    errors, last_error : failures of the writer (it carries on, the loop never notices).
    record_path, live_url : where the data goes (``None`` when off).
    writer_pid : pid of the process making the Rerun calls.
    """

    def __init__(self, session: Any = None, *, cfg: Any = None, virtual: bool | None = None,
                 record_path: str | Path | Literal[False] | None = None,
                 grpc: bool | None = None, grpc_port: int | None = None,
                 connect_url: str | None = None, ring_capacity: int | None = None,
                 drain_interval_s: float | None = None, mode: str = "process",
                 cancel: Callable[[], bool] = bool) -> None:
        if mode not in MODES:
            raise ValueError(f"mode={mode!r}: expected one of {MODES}")
        self.cfg = session.cfg if cfg is None else cfg
        tc = self.cfg.telemetry
        self.session: Any = None
        self.stats: Any = None
        self.events: Any = None
        self.virtual = (bool(getattr(getattr(session, "clock", None), "virtual", False))
                        if virtual is None else virtual)
        self._given_session = session
        self.start_time = _dt.datetime.now()
        if record_path is False:
            self.record_path: Path | None = None
        elif record_path is None:
            self.record_path = (default_record_path(tc.record_dir, self.start_time)
                                if tc.record else None)
        else:
            self.record_path = Path(record_path)
        self.record_files: list[Path] = [self.record_path] if self.record_path else []
        self.grpc = tc.grpc if grpc is None else grpc
        self.bind_ip = tc.bind_ip
        self.grpc_port = tc.grpc_port if grpc_port is None else grpc_port
        if self.grpc and self.grpc_port == 0:  # telemetry.grpc_port = 0: any free port
            self.grpc_port = free_port(self.bind_ip)
        self.live_url = live_url(self.bind_ip, self.grpc_port) if self.grpc else None
        self.connect_url = tc.connect_url if connect_url is None else connect_url
        self.ring_capacity = tc.ring_capacity if ring_capacity is None else ring_capacity
        self.drain_interval_s = (tc.drain_interval_s if drain_interval_s is None
                                 else drain_interval_s)
        self.recording_id = uuid.uuid4().hex  # one per run, as Rerun's recording id
        self.mode = mode
        self.cancel = cancel
        self.start_timeout_s = tc.writer_start_timeout_s
        self.sent_rows = 0
        self.dropped_rows = 0
        self.lost_rows = 0
        self._loss_warned = False  # a loss was announced (once per run)
        self.recorded_rows: int | None = None
        self.drains = 0
        self.errors = 0
        self.last_error = ""
        self.writer_pid: int | None = None
        self._sent = 0  # next row index (== cycle number) to send
        self._events_sent = 0
        self._cut_to: dict[str, int] = {}  # a failed file: the size the writer cut it to
        self._dropped_reported = 0
        self._dead = False
        self._confirmed = False  # the writer's "closed" report came
        self._ready = False
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._reader: Any = None
        self._thread: threading.Thread | None = None
        self._transport: _ThreadTransport | _ProcessTransport | None = None
        self.warn: Any = lambda text: print(f"maglev-rt: warning: {text}", file=sys.stderr,
                                            flush=True)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Telemetry:
        """:meth:`open`, then :meth:`attach` the session given to the constructor."""
        return self.open().attach(self._given_session)

    def open(self) -> Telemetry:
        """Before the device opens: check the port, start the writer and wait until it is
        ready, at most ``start_timeout_s`` (module doc, "Start-up and loss").

        Raises
        ------
        TelemetryError : the live-view port is taken.
        """
        if self.grpc:
            check_port_free(self.bind_ip, self.grpc_port)
        if self.record_path is not None:
            self.record_path.parent.mkdir(parents=True, exist_ok=True)
        spec = self.writer_spec()
        try:
            self._transport = (_ThreadTransport(spec) if self.mode == "thread"
                               else _ProcessTransport(spec))
            self.writer_pid = self._transport.pid
            self._transport.handshake(self.start_timeout_s, self.cancel)
            self._ready = True
        except Exception as e:
            why = (f"{e} (waited {self.start_timeout_s:g} s); the run goes on without "
                   "telemetry, every row counted as dropped")
            self._fail(why)
            if not self.cancel():
                self.warn(why)
        return self

    def writer_spec(self) -> WriterSpec:
        """The writer's sinks and the static data the configuration gives (config, limits)."""
        from maglev_rt.config import format_effective

        cfg, tc = self.cfg, self.cfg.telemetry
        return WriterSpec(
            recording_id=self.recording_id,
            recording_name=f"maglev_rt {self.start_time:%Y-%m-%d %H:%M:%S}",
            record_path=None if self.record_path is None else str(self.record_path),
            grpc=self.grpc, bind_ip=self.bind_ip, grpc_port=self.grpc_port,
            connect_url=self.connect_url, config_toml=format_effective(cfg),
            u_limits_v=(float(cfg.rig.u_min_v), float(cfg.rig.u_max_v)),
            max_file_bytes=int(tc.max_file_mb * 1e6), rotate_s=tc.rotate_s,
            keep_files=tc.keep_files, lower_priority=not self.virtual,
            envelope_v=(float(cfg.safety.y_min_v), float(cfg.safety.y_max_v)),
            period_s=float(cfg.loop.period_s),
            budget_fractions=(float(cfg.deadline.compute_budget_fraction),
                              float(cfg.deadline.qp_budget_fraction)))

    def attach(self, session: Any) -> Telemetry:
        """The session is built (device open): send its model, start draining its ring."""
        self.session = session
        self.stats = session.stats
        self.events = session.supervisor.events
        if not self._dead:
            self._send(("model", *model_static(session)))
            self._reader = self.stats.add_reader("telemetry", self.ring_capacity)
            self._wake = self._reader.wake
        self._thread = threading.Thread(target=self._run, name="maglev-telemetry", daemon=True)
        self._thread.start()
        return self

    @property
    def writer_failed(self) -> bool:
        """The writer did not start, or died: rows are being counted as dropped."""
        return self._dead

    def abandon(self) -> None:
        """The run did not start (the device failed): stop the writer, remove the file."""
        t, self._transport = self._transport, None
        if t is not None:
            try:
                t.close(5.0)
            except TelemetryError:
                t.kill()
        if self.record_path is not None:
            with contextlib.suppress(OSError):
                self.record_path.unlink()

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> dict[str, Any]:
        """After the loop: send every remaining row, flush and close the sinks (the ``.rrd``
        gets its footer, the live server stops), all within ``timeout_s`` (half of it for
        the backlog), else the writer is killed. Rows it never confirmed are counted lost
        and warned. Returns :meth:`summary`."""
        end = time.monotonic() + timeout_s
        self._stop.set()
        self._wake.set()
        if isinstance(self._transport, _ProcessTransport):  # before the join: the backlog
            restore_priority(self._transport.pid)  # the drain thread waits on goes out
        if self._thread is not None:
            self._thread.join(timeout_s / 2)
            if self._thread.is_alive():  # blocked on a stalled writer: give up on it
                self._fail("drain thread still blocked at close; writer killed")
                if self._transport is not None:
                    self._transport.kill()
                self._thread.join(KILL_WAIT_S)  # its blocked write fails: rows counted
        t, self._transport = self._transport, None
        if t is not None and not self._dead:
            try:
                self._reports(t.poll())
                self._reports(t.close(max(end - time.monotonic(), 0.1)))
            except TelemetryError as e:
                self._fail(str(e))
        elif t is not None:
            t.kill()
        if t is not None and not self._confirmed:  # given up on: its reports not read yet
            with contextlib.suppress(OSError, ValueError):  # ("lost" names a file's cut)
                self._reports(t.poll())
        for path, size in self._cut_to.items():  # a writer killed before its final cut
            cut_back(path, size)
        if self._reader is not None:
            self.stats.release(self._reader)
        if not self._confirmed and self.sent_rows > self.lost_rows:
            self.warn(f"telemetry: {self.sent_rows - self.lost_rows} rows sent to the writer "
                      "were never confirmed recorded: counted lost (the recording may hold "
                      "some of them)")
            self.lost_rows = self.sent_rows
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """Counters for the run summary (``"telemetry"`` of ``--stats-json``)."""
        return {"sent_rows": self.sent_rows, "dropped_rows": self.dropped_rows,
                "lost_rows": self.lost_rows, "recorded_rows": self.recorded_rows,
                "drains": self.drains, "errors": self.errors, "last_error": self.last_error,
                "record_path": str(self.record_path) if self.record_path else None,
                "record_files": [str(f) for f in self.record_files],
                "live_url": self.live_url, "recording_id": self.recording_id,
                "mode": self.mode}

    # ------------------------------------------------------------------ drain thread
    def _run(self) -> None:
        while True:
            final = self._stop.is_set()
            try:
                self._drain()
                if self._reader is not None and not self._dead:
                    self.stats.advance(self._reader, self._sent)
                if self._transport is not None and not self._dead:
                    self._reports(self._transport.poll())
            except Exception as e:  # a bug here must not end telemetry silently
                self.errors += 1
                self.last_error = f"drain: {type(e).__name__}: {e}"
            if final:
                return
            self._wake.wait(self.drain_interval_s)
            self._wake.clear()

    def _reports(self, msgs: list[tuple[Any, ...]]) -> None:
        """Take the writer's reports: ``("lost", new, reason, path, cut_bytes)`` and
        ``("closed", ...)``."""
        for m in msgs:
            if m[0] == "lost":
                self._cut_to[str(m[3])] = int(m[4])
                self.lost_rows += int(m[1])
                self.last_error = str(m[2])
                self._warn_loss()
            elif m[0] == "closed":
                self._confirmed = True
                _, rows, errors, last, recorded, lost, files = m
                if files:
                    self.record_files = [Path(f) for f in files]
                self.dropped_rows += max(self.sent_rows - int(rows), 0)
                self.sent_rows = int(rows)
                self.errors += int(errors)
                self.last_error = str(last) or self.last_error
                self.recorded_rows = None if recorded is None else int(recorded)
                if int(lost) > 0:  # maybe first heard of at close (a run shorter than
                    self._warn_loss()  # the writer's first flush)
                self.lost_rows = int(lost)

    def _warn_loss(self) -> None:
        """The first loss of the run: an error and a warning (``last_error``)."""
        if not self._loss_warned:
            self._loss_warned = True
            self.errors += 1
            self.warn(f"telemetry: {self.last_error}")

    def _fail(self, why: str) -> None:
        """The writer is given up on: from now on every row is dropped; once the run is
        on, that is warned and an event at once (``drop_bursts``)."""
        if not self._dead and self.session is not None:
            self.warn(f"telemetry: {why.removeprefix('telemetry ')}; rows not sent yet are "
                      "dropped (counted)")
            append_event(self.session, "telemetry", f"writer lost ({why}): every row from "
                         f"cycle {self._sent} on is dropped")
        self._dead = True
        self.errors += 1
        self.last_error = why
        if self._reader is not None:
            self.stats.release(self._reader)

    def _send(self, msg: tuple[Any, ...]) -> bool:
        if self._dead or self._transport is None:
            return False
        try:
            self._transport.send(msg)
            return True
        except OSError as e:  # the writer process is gone
            self._fail(f"telemetry writer lost: {e}")
            return False

    def _drain(self) -> int:
        """Send the new events and rows ``[sent, count)``; returns rows sent."""
        self._send_events()
        rows = self._drain_rows()
        self._send_events()  # a drop found just now is an event too
        return rows

    def _drain_rows(self) -> int:
        st = self.stats
        stop = st.count
        lo = max(self._sent, stop - self.ring_capacity, stop - st.capacity + 1)
        if lo > self._sent:
            self.dropped_rows += lo - self._sent
            self._sent = lo
        if stop <= lo:
            self._report_dropped()
            return 0
        if self._dead:
            self.dropped_rows += stop - lo
            self._sent = stop
            return 0

        block = _copy_block(st.col, st.capacity, lo, stop)
        first_ok = st.count - st.capacity + 1  # rows below were overwritten meanwhile
        if first_ok > lo:
            cut = min(first_ok - lo, stop - lo)
            self.dropped_rows += cut
            lo += cut
            block = block[:, cut:]
        self._sent = stop
        self._report_dropped()
        rows = stop - lo
        if rows <= 0:
            return 0
        if not self._send(("rows", block)):
            self.dropped_rows += rows
            return 0
        self.sent_rows += rows
        self.drains += 1
        time.sleep(0)  # let a waiting control thread have the GIL
        return rows

    def _report_dropped(self) -> None:
        new = self.dropped_rows - self._dropped_reported
        if new <= 0 or self._dead:
            return
        self._dropped_reported = self.dropped_rows
        st = self.stats
        i = max(min(self._sent, st.count - 1), 0)
        t_s = float(st.col["t_s"][i % st.capacity])
        append_event(self.session, "telemetry", f"{new} rows dropped (ring full: writer or "
                     f"viewer too slow); {self.dropped_rows} in total", cycle=i, t_s=t_s)
        self._send(("dropped", i, t_s, self.dropped_rows))

    def _send_events(self) -> None:
        if not self._ready or self.events.total <= self._events_sent:
            return
        events, missed, self._events_sent = self.events.since(self._events_sent)
        new = [(e.cycle, e.t_s, e.kind, e.state_from, e.state_to, e.reason) for e in events]
        if missed:
            st = new[0] if new else (0, 0.0, "", "", "", "")
            new.insert(0, (st[0], st[1], "info", st[3], st[3],
                           f"{missed} events left the supervisor's event ring unsent"))
        self._send(("events", new))


def open_telemetry(cfg: Any, virtual: bool, record: str | None = None,
                   no_record: bool = False, **kw: Any) -> Telemetry | None:
    """Telemetry for ``maglev-rt run``, opened before the device (then :meth:`Telemetry.attach`).

    ``None`` when ``telemetry.enabled`` is false, unless ``--record`` asks for a file
    anyway (then only the file: no live view).

    Parameters
    ----------
    cfg : the configuration.
    virtual : a virtual-time run (the writer keeps its priority; the loop waits for it).
    record : ``--record PATH.rrd`` (overrides ``record_dir`` and ``record = false``).
    no_record : ``--no-record``.
    kw : other :class:`Telemetry` keywords.

    Raises
    ------
    TelemetryError : the live-view port is taken.
    """
    if not cfg.telemetry.enabled:
        if not record or no_record:
            return None
        kw = {"grpc": False, "connect_url": ""} | kw
    path: str | Literal[False] | None = False if no_record else (record or None)
    return Telemetry(cfg=cfg, virtual=virtual, record_path=path, **kw).open()
