"""Telemetry: ring -> Rerun, read back sample for sample, live stream, back-pressure, sockets.

Helpers shared with ``test_viewer_browser.py``: :func:`listening_sockets`,
:func:`descendants`, :func:`rerun_env`, :func:`LineReader`, :func:`write_config`.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from maglev_rt.config import Config
from maglev_rt.runtime.session import build_session
from maglev_rt.runtime.stats import CycleStats
from maglev_rt.runtime.supervisor import EventLog
from maglev_rt.services.telemetry import Telemetry, TelemetryError, free_port
from maglev_rt.services.telemetry_writer import BLOCK_COLUMNS, BLUEPRINT_VIEWS, SERIES_COLUMNS
from maglev_rt.services.viewer import disable_analytics, rerun_binary, viewer_env

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- helpers
def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it (from ``/proc/*/stat``)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            parent[int(d)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = [pid], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _proc_ip(hexip: str) -> str:
    raw = bytes.fromhex(hexip)
    if len(raw) == 4:
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    return socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))


def listening_sockets(pids: list[int]) -> list[tuple[str, str, int]]:
    """``(proto, ip, port)`` of the TCP sockets in LISTEN and the bound UDP sockets that
    these processes hold (``/proc/PID/fd`` inodes matched against ``/proc/net/*``)."""
    inodes: set[str] = set()
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    out = []
    for proto, listen_state in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[3] != listen_state or f[9] not in inodes:
                continue
            hexip, hexport = f[1].split(":")
            out.append((proto, _proc_ip(hexip), int(hexport, 16)))
    return out


def assert_loopback_only(socks: list[tuple[str, str, int]]) -> None:
    import ipaddress

    bad = [s for s in socks if not ipaddress.ip_address(s[1]).is_loopback]
    assert not bad, f"listening on non-loopback addresses: {bad} (all: {socks})"


def rerun_env(tmp: Path) -> dict[str, str]:
    """Environment for the rerun binary: HOME in ``tmp``, analytics disabled there."""
    env = viewer_env(tmp / "rerun-home")
    disable_analytics(rerun_binary(), env)
    return env


class LineReader:
    """Collects a subprocess's output lines on a thread; :meth:`wait_for` a substring."""

    def __init__(self, stream: Any) -> None:
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self._t.start()

    def _pump(self, stream: Any) -> None:
        for line in stream:
            self.lines.append(line)
            self._q.put(line)

    def wait_for(self, needle: str, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                line = self._q.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                break
            if needle in line:
                return line
        raise AssertionError(f"no line containing {needle!r} in {timeout_s} s; got "
                             f"{''.join(self.lines)[-3000:]}")


def write_config(tmp: Path, grpc_port: int, extra: str = "") -> Path:
    """A config with the live view on ``grpc_port``, runs and the control socket in
    ``tmp``."""
    p = tmp / "cfg.toml"
    p.write_text(f"[telemetry]\ngrpc_port = {grpc_port}\nrecord_dir = \"{tmp / 'runs'}\"\n"
                 f"[control]\nsocket_path = \"{tmp / 'ctl.sock'}\"\n" + extra)
    return p


def read_rrd(path: Path) -> Any:
    from tools.plot_recording import read_recording

    return read_recording(path)


def _scalars(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, cycle, values (rows, k)) of one entity, read directly with RrdReader."""
    from rerun.chunk import RrdReader

    t, c, v = [], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for ch in RrdReader(str(path)).stream().filter(content=entity, has_timeline="t"):
            rb = ch.to_record_batch()
            if "Scalars:scalars" not in rb.schema.names:
                continue
            t.append(rb.column("t").cast("int64").to_numpy())
            c.append(rb.column("cycle").to_numpy())
            col = rb.column("Scalars:scalars")
            flat = col.flatten().to_numpy(zero_copy_only=False)
            v.append(flat.reshape(rb.num_rows, -1))
    if not t:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 1))
    tt, cc, vv = np.concatenate(t), np.concatenate(c), np.concatenate(v)
    o = np.argsort(cc, kind="stable")
    return tt[o], cc[o], vv[o]


# ----------------------------------------------------------------------------- read-back
@pytest.fixture(scope="module")
def virtual_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A virtual-time run recorded through the writer process (and the live server)."""
    tmp = tmp_path_factory.mktemp("virtual_run")
    s = build_session(Config(), "virtual", 2.0)
    tel = Telemetry(s, record_path=tmp / "run.rrd", grpc=True, grpc_port=free_port(),
                    ring_capacity=s.stats.capacity - 1, mode="process").start()
    s.run()
    summ = tel.close()
    return {"session": s, "summary": summ, "path": tmp / "run.rrd"}


def _check_readback(s: Any, summ: dict[str, Any], path: Path) -> None:
    st = s.stats
    n = st.count
    assert summ["dropped_rows"] == 0 and summ["errors"] == 0, summ
    assert summ["sent_rows"] == n
    t_ns = np.round(st.retained("t_s") * 1e9).astype(np.int64)
    for entity, cols in SERIES_COLUMNS.items():
        t, c, v = _scalars(path, entity)
        assert len(c) == n, f"{entity}: {len(c)} rows for {n} cycles"
        np.testing.assert_array_equal(c, np.arange(n), err_msg=entity)
        np.testing.assert_array_equal(t, t_ns, err_msg=entity)
        want = np.column_stack([st.retained(k).astype(np.float64) for k in cols])
        np.testing.assert_array_equal(v, want, err_msg=entity)  # NaN == NaN here
    _, c, lim = _scalars(path, "/plot/u_limits")
    assert len(c) == n and np.all(lim == [s.cfg.rig.u_min_v, s.cfg.rig.u_max_v])
    _, c, misses = _scalars(path, "/qp/misses")
    np.testing.assert_array_equal(misses[:, 0], np.cumsum(st.retained("miss") != 0))

    rec = read_rrd(path)
    assert rec.application_id == "maglev_rt" and rec.recording_id == summ["recording_id"]
    texts = [e[3] for e in rec.events]
    assert len(s.supervisor.events) >= 3
    for e in s.supervisor.events:
        hits = [x for x in texts if e.reason in x and f"[{e.kind}]" in x]
        assert hits, f"event {e} missing from /events: {texts}"
    assert "```toml" in rec.static["/config"]["TextDocument:text"][0][0]
    assert "ad" in rec.static["/model"]["TextDocument:text"][0][0]
    assert {"/model/ad", "/model/bd", "/model/cd", "/model/p_a", "/model/q_a"} <= set(rec.static)
    assert rec.blueprints == 1
    names = _blueprint_view_names(path)
    assert set(BLUEPRINT_VIEWS) <= names, names


def _blueprint_view_names(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    r = RrdReader(str(path))
    names: set[str] = set()
    for ch in r.stream(store=r.blueprints()[0]):
        rb = ch.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            names.update(x[0] for x in rb.column("ViewBlueprint:display_name").to_pylist() if x)
    return names


def test_readback_equals_stats_sample_for_sample(virtual_run: dict[str, Any]) -> None:
    _check_readback(virtual_run["session"], virtual_run["summary"], virtual_run["path"])


def test_readback_thread_mode(tmp_path: Path) -> None:
    s = build_session(Config(), "virtual", 1.0)
    tel = Telemetry(s, record_path=tmp_path / "t.rrd", grpc=False,
                    ring_capacity=s.stats.capacity - 1, mode="thread").start()
    s.run()
    _check_readback(s, tel.close(), tmp_path / "t.rrd")


def test_plot_recording_writes_pngs(virtual_run: dict[str, Any], tmp_path: Path) -> None:
    from tools.plot_recording import main

    assert main([str(virtual_run["path"]), "--out", str(tmp_path / "plots")]) == 0
    for name in ("gap.png", "coil.png", "timing.png", "solver.png"):
        p = tmp_path / "plots" / name
        assert p.stat().st_size > 10_000, name
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "running -> landing" in (tmp_path / "plots" / "events.txt").read_text()


# ----------------------------------------------------------------------------- ring logic
class _FakeTransport:
    def __init__(self) -> None:
        self.msgs: list[tuple[Any, ...]] = []
        self.pid = os.getpid()

    def send(self, msg: tuple[Any, ...]) -> None:
        self.msgs.append(msg)

    def poll(self) -> list[tuple[Any, ...]]:
        return []

    def close(self, timeout_s: float) -> tuple[Any, ...]:
        rows = sum(m[1].shape[1] for m in self.msgs if m[0] == "rows")
        return "closed", rows, 0, "", None, 0

    def kill(self) -> None:
        pass


def _fake_telemetry(capacity: int, ring: int) -> tuple[Telemetry, CycleStats, _FakeTransport]:
    st = CycleStats(capacity)
    session = SimpleNamespace(cfg=Config(), stats=st,
                              supervisor=SimpleNamespace(events=EventLog(), state=1))
    tel = Telemetry(session, record_path=False, grpc=False, ring_capacity=ring)
    fake = _FakeTransport()
    tel._transport = fake  # type: ignore[assignment]
    tel._ready = True
    tel.session, tel.stats, tel.events = session, st, session.supervisor.events
    return tel, st, fake


def _publish(st: CycleStats, rows: int) -> None:
    for _ in range(rows):
        k = st.count
        i = k % st.capacity
        st.col["cycle"][i] = k
        st.col["t_s"][i] = k * 0.005
        st.col["y_v"][i] = k * 0.1
        st.count += 1


def _sent_cycles(fake: _FakeTransport) -> list[int]:
    return [int(c) for m in fake.msgs if m[0] == "rows" for c in m[1][0]]


def test_ring_drops_are_counted_and_never_torn() -> None:
    tel, st, fake = _fake_telemetry(capacity=16, ring=8)
    _publish(st, 5)
    assert tel._drain() == 5  # every published row is complete
    _publish(st, 20)  # count 25: rows 5..16 left the ring (last 8 rows: 17..24)
    assert tel._drain() == 8  # 17..24
    assert tel.dropped_rows == 12
    assert tel._drain() == 0
    assert _sent_cycles(fake) == [0, 1, 2, 3, 4, *range(17, 25)]
    y = BLOCK_COLUMNS.index("y_v")
    for m in fake.msgs:
        if m[0] == "rows":  # the values belong to their cycle (wrap-around copied right)
            np.testing.assert_allclose(m[1][y], m[1][0] * 0.1)
    drops = [m for m in fake.msgs if m[0] == "dropped"]
    assert drops and drops[-1][3] == 12
    assert tel.sent_rows + tel.dropped_rows == st.count

    # the loop laps the copy: rows overwritten meanwhile are cut, not sent torn
    import maglev_rt.services.telemetry as tm

    orig = tm._copy_block

    def lapped(col: Any, capacity: int, lo: int, stop: int) -> Any:
        out = orig(col, capacity, lo, stop)
        _publish(st, 6)  # the control thread ran on during the copy
        return out

    _publish(st, 8)  # count 33, sent 25
    tm._copy_block = lapped
    try:
        n = tel._drain()  # copies 25..32, then count 39: rows < 24 overwritten
    finally:
        tm._copy_block = orig
    assert n == 8 and tel.dropped_rows == 12
    tel._drain()
    assert tel.sent_rows + tel.dropped_rows == st.count
    # now a lap that does overwrite copied rows
    _publish(st, 2)  # count 41, sent 39

    def big_lap(col: Any, capacity: int, lo: int, stop: int) -> Any:
        out = orig(col, capacity, lo, stop)
        _publish(st, 15)  # count 56: rows <= 40 may be overwritten
        return out

    tm._copy_block = big_lap
    try:
        assert tel._drain() == 0  # rows 39, 40 copied, then overwritten: dropped
    finally:
        tm._copy_block = orig
    assert tel.dropped_rows == 14
    tel._drain()
    assert tel.sent_rows + tel.dropped_rows == st.count
    assert sorted(set(_sent_cycles(fake))) == _sent_cycles(fake)  # in order, no repeats


def test_stalled_writer_in_virtual_time_loop_waits_nothing_dropped(tmp_path: Path) -> None:
    """A sink that blocks inside ``send_columns`` for a while (thread mode): in virtual time
    the loop waits for the writer instead of dropping rows (there is no real time to
    protect), so the recording holds every cycle."""
    s = build_session(Config(), "virtual", 4.0)
    tel = Telemetry(s, record_path=tmp_path / "stall.rrd", grpc=False, ring_capacity=100,
                    drain_interval_s=0.001, mode="thread").start()
    calls = [0]
    release = threading.Event()
    threading.Timer(1.0, release.set).start()
    waited_at: list[int] = []

    def wrap(writer: Any) -> None:
        real_send = writer.send_columns

        def blocking(*a: Any, **k: Any) -> None:
            calls[0] += 1
            if calls[0] == 1:  # the first row batch: block for a second
                release.wait(30)
                waited_at.append(s.stats.count)
            real_send(*a, **k)

        writer.send_columns = blocking

    while tel._transport.writer is None:  # type: ignore[union-attr]
        time.sleep(0.001)
    wrap(tel._transport.writer)  # type: ignore[union-attr]
    s.run()
    summ = tel.close()
    n = s.stats.count
    assert waited_at and waited_at[0] <= 101 + s.stats.capacity, waited_at  # the loop waited
    assert summ["dropped_rows"] == 0 and summ["sent_rows"] == n, summ
    _, c, v = _scalars(tmp_path / "stall.rrd", "/plot/y")
    np.testing.assert_array_equal(c, np.arange(n))
    np.testing.assert_array_equal(v[:, 0], s.stats.retained("y_v"))


def _period_kept(s: Any) -> None:
    t = s.stats.retained("t_s")
    period = s.cfg.loop.period_s
    assert abs(float(np.median(np.diff(t))) - period) < 0.02 * period
    assert s.loop.skipped_periods <= max(3, 0.02 * s.stats.count), s.loop.skipped_periods


def test_backpressure_stopped_writer_process_loop_keeps_period(tmp_path: Path) -> None:
    """The writer process is frozen (SIGSTOP): the pipe fills, the drain thread blocks in
    ``os.write``, rows age out of the ring and are counted; the 200 Hz loop keeps its
    period. After SIGCONT the rest arrives intact."""
    s = build_session(Config(), "real", 4.0, open_device=False)  # opened by run(); ~800
    # rows: more than the pipe holds
    tel = Telemetry(s, record_path=tmp_path / "bp.rrd", grpc=False, ring_capacity=50).start()
    assert tel.writer_pid is not None and tel.writer_pid != os.getpid()
    os.kill(tel.writer_pid, signal.SIGSTOP)
    try:
        s.run()
    finally:
        os.kill(tel.writer_pid, signal.SIGCONT)
    summ = tel.close()
    n = s.stats.count
    _period_kept(s)
    assert summ["dropped_rows"] > 0, summ
    assert summ["sent_rows"] + summ["dropped_rows"] == n
    _, c, v = _scalars(tmp_path / "bp.rrd", "/plot/u")
    assert len(c) == summ["sent_rows"]
    np.testing.assert_array_equal(v[:, 0], s.stats.retained("u_v")[c])


def test_busy_port_is_a_clear_error() -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        port = blocker.getsockname()[1]
        s = build_session(Config(), "virtual", 0.1)
        with pytest.raises(TelemetryError, match=f"127.0.0.1:{port}") as e:
            Telemetry(s, record_path=False, grpc=True, grpc_port=port).start()
        assert "telemetry.grpc_port" in str(e.value) and "0 picks a free one" in str(e.value)
        s.device.close()


def test_grpc_port_0_picks_a_free_port_and_says_which() -> None:
    """``telemetry.grpc_port = 0``: two daemons on one machine need not edit their config."""
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 9876 if _port_free(9876) else 0))
        blocker.listen()
        s = build_session(Config(), "virtual", 0.1)
        tel = Telemetry(s, record_path=False, grpc=True, grpc_port=0).start()
        try:
            assert tel.grpc_port not in (0, blocker.getsockname()[1])
            assert tel.live_url == f"rerun+http://127.0.0.1:{tel.grpc_port}/proxy"
            assert ("tcp", "127.0.0.1", tel.grpc_port) in listening_sockets(
                descendants(os.getpid()))
        finally:
            s.run()
            tel.close()


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


# ----------------------------------------------------------------------------- live
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "maglev_rt.cli", *args]


def test_live_stream_to_rerun_binary_and_loopback_only(tmp_path: Path) -> None:
    """`maglev-rt run` on the real clock; the rerun binary (a second process) saves the
    live stream to a file; a second viewer vanishes mid-run; the daemon (and its writer
    process) listen on loopback only; the saved stream equals the daemon's recording."""
    port = free_port()
    cfg = write_config(tmp_path, port)
    env = rerun_env(tmp_path)
    daemon = subprocess.Popen(
        _cli("run", "--config", str(cfg), "--clock", "real", "--duration", "3", "--quiet",
             "--record", str(tmp_path / "daemon.rrd"), "--stats-json", str(tmp_path / "s.json")),
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)))
    viewers: list[subprocess.Popen[bytes]] = []
    try:
        assert daemon.stdout is not None
        out = LineReader(daemon.stdout)
        line = out.wait_for("live view rerun+http", 60)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        assert url in line
        exe = str(rerun_binary())
        for name in ("live.rrd", "vanish.rrd"):
            viewers.append(subprocess.Popen(
                [exe, "--save", str(tmp_path / name), "--bind", "127.0.0.1", "--port",
                 str(free_port()), url], env=env, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL))
        time.sleep(1.0)
        socks = listening_sockets(descendants(daemon.pid))
        assert ("tcp", "127.0.0.1", port) in socks, socks
        assert_loopback_only(socks)
        assert_loopback_only(listening_sockets([v.pid for v in viewers]))
        viewers[1].kill()  # a viewer that vanishes
        viewers[1].wait(10)
        assert daemon.wait(60) == 0, "".join(out.lines)
    finally:
        if daemon.poll() is None:
            daemon.kill()
        for v in viewers:
            if v.poll() is None:
                v.send_signal(signal.SIGTERM)
            v.wait(10)
    summ = json.loads((tmp_path / "s.json").read_text())
    tel = summ["telemetry"]
    assert tel["sent_rows"] == summ["cycles"] and tel["dropped_rows"] == 0, tel
    assert summ["skipped_periods"] <= max(3, 0.02 * summ["cycles"])
    _, c_own, v_own = _scalars(tmp_path / "daemon.rrd", "/plot/y")
    _, c_live, v_live = _scalars(tmp_path / "live.rrd", "/plot/y")
    assert len(c_own) == summ["cycles"]
    np.testing.assert_array_equal(c_live, c_own)
    np.testing.assert_array_equal(v_live, v_own)
    assert read_rrd(tmp_path / "live.rrd").blueprints >= 1


def test_run_record_flags(tmp_path: Path) -> None:
    """Default: one ``record_dir/<start time>.rrd`` per run; ``--no-record``: none."""
    cfg = write_config(tmp_path, free_port(), "")
    cfg.write_text(cfg.read_text().replace("[telemetry]\n", "[telemetry]\ngrpc = false\n"))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(_cli("run", "--config", str(cfg), "--clock", "virtual", "--duration",
                            "0.5", "--stats-json", str(tmp_path / "a.json")),
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    files = sorted((tmp_path / "runs").glob("*.rrd"))
    assert len(files) == 1 and files[0].stem[:8].isdigit()
    summ = json.loads((tmp_path / "a.json").read_text())
    assert summ["telemetry"]["record_path"] == str(files[0])
    assert summ["telemetry"]["live_url"] is None
    assert f"recording {files[0]}" in r.stdout
    r = subprocess.run(_cli("run", "--config", str(cfg), "--clock", "virtual", "--duration",
                            "0.5", "--no-record", "--stats-json", str(tmp_path / "b.json")),
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert len(list((tmp_path / "runs").glob("*.rrd"))) == 1
    assert json.loads((tmp_path / "b.json").read_text())["telemetry"]["record_path"] is None


def test_the_writer_is_put_back_under_the_normal_scheduler_every_thread_of_it() -> None:
    """``restore_priority`` (after the loop) undoes the writer's nice 10 for every
    thread of the writer, so it gets the CPU to flush and close on a busy machine."""
    from maglev_rt.services.telemetry import restore_priority

    code = """
import os, sys, threading
from maglev_rt.services.telemetry_writer import WRITER_NICE
stop = threading.Event()
threading.Thread(target=stop.wait).start()
os.setpriority(os.PRIO_PROCESS, 0, WRITER_NICE)  # as the writer child does
print("ready", flush=True)
sys.stdin.readline()
tids = [int(t) for t in os.listdir("/proc/self/task")]
pol = {os.sched_getscheduler(t) for t in tids}
nice = {os.getpriority(os.PRIO_PROCESS, t) for t in tids}
stop.set()
print(sorted(pol) == [os.SCHED_OTHER] and sorted(nice) == [0], pol, nice)
"""
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdin is not None
        assert p.stdout.readline().strip() == "ready"
        restore_priority(p.pid)
        out, _ = p.communicate("\n", timeout=60)
    finally:
        p.kill()
    assert out.startswith("True"), out



def _blueprint_axes(path: Path) -> dict[str, tuple[float, float]]:
    """View name -> its fixed y range (``ScalarAxis``), read back from the file's blueprint."""
    from rerun.chunk import RrdReader

    r = RrdReader(str(path))
    names: dict[str, str] = {}
    ranges: dict[str, tuple[float, float]] = {}
    for ch in r.stream(store=r.blueprints()[0]):
        rb = ch.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            names[ch.entity_path] = rb.column("ViewBlueprint:display_name").to_pylist()[0][0]
        if "ScalarAxis:range" in rb.schema.names:
            lo, hi = rb.column("ScalarAxis:range").to_pylist()[0][0]
            ranges[ch.entity_path.removesuffix("/ScalarAxis")] = (lo, hi)
    return {names[v]: r_ for v, r_ in ranges.items()}


def _texts(path: Path, entity: str, component: str) -> list[tuple[int, str]]:
    """(cycle, text) of a temporal text entity, read with RrdReader."""
    from rerun.chunk import RrdReader

    r = RrdReader(str(path))
    out: list[tuple[int, str]] = []
    for ch in r.stream(store=r.recordings()[0]):
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        out += [(int(c), t[0]) for c, t in zip(rb.column("cycle").to_pylist(),
                                                rb.column(component).to_pylist(), strict=True)]
    return sorted(out)


def test_blueprint_reads_at_a_glance(virtual_run: dict[str, Any]) -> None:
    """Read back from the recording: the gap, coil and timing panels have fixed axes that
    span the envelope, the limits and the period; the envelope and the period and budget
    lines are drawn; each state is a named series; /status names the state; every event
    has its kind's level."""
    from maglev_rt.control.codes import EVENT_LEVELS, STATE_NAMES

    s, path = virtual_run["session"], virtual_run["path"]
    cfg, n = s.cfg, s.stats.count
    axes = _blueprint_axes(path)
    y_lo, y_hi = cfg.safety.y_min_v, cfg.safety.y_max_v
    lo, hi = axes["Gap vs reference"]
    assert lo < y_lo and hi > y_hi and (hi - lo) <= 1.25 * (y_hi - y_lo), axes
    lo, hi = axes["Coil voltage"]
    assert lo < cfg.rig.u_min_v and hi > cfg.rig.u_max_v, axes
    period_us = cfg.loop.period_s * 1e6
    assert axes["Timing"][0] == 0 and period_us < axes["Timing"][1] <= 1.5 * period_us, axes
    assert axes["State"] == (-0.5, len(STATE_NAMES) - 0.5)
    _, c, env = _scalars(path, "/plot/envelope")
    assert c[0] == 0 and c[-1] == n - 1 and np.all(env == [y_lo, y_hi]), (c, env)
    _, _, bud = _scalars(path, "/timing/budgets_us")
    d = cfg.deadline
    np.testing.assert_allclose(bud[0], [period_us, d.compute_budget_fraction * period_us,
                                        d.qp_budget_fraction * period_us])
    state = s.stats.retained("state")
    for code, name in enumerate(STATE_NAMES):
        held = np.flatnonzero(state == code)
        if held.size:
            _, c, v = _scalars(path, f"/state/{name}")
            np.testing.assert_array_equal(c, held, err_msg=name)
            assert np.all(v == code)
    status = _texts(path, "/status", "TextDocument:text")
    assert status and status[-1][1].strip() == f"# {STATE_NAMES[s.supervisor.state]}", status
    events = read_rrd(path).events
    kinds = {e.reason: e.kind for e in s.supervisor.events}
    for _, _, level, text in events:
        kind = text.split("]", 1)[0].lstrip("[")
        assert level == EVENT_LEVELS[kind], (level, text)
    assert {e.kind for e in s.supervisor.events} <= set(kinds.values())


def test_a_fault_puts_its_reason_in_the_status_banner(tmp_path: Path) -> None:
    """A sensor fault (hal.sim.fault = "nan"): /status says FAULT with the reason from then
    on (through ramp_down and safe), and the fault's event is an ERROR."""
    from maglev_rt.config import with_overrides

    cfg = with_overrides(Config(), {"hal.sim.fault": "nan", "hal.sim.fault_after_s": 0.3})
    s = build_session(cfg, "virtual", 2.0)
    tel = Telemetry(s, record_path=tmp_path / "f.rrd", grpc=False, mode="thread").start()
    s.run()
    tel.close()
    reason = s.supervisor.fault_reason
    assert reason
    status = _texts(tmp_path / "f.rrd", "/status", "TextDocument:text")
    first = next(i for i, (_, t) in enumerate(status) if t.startswith("# FAULT"))
    assert all(t.startswith(f"# FAULT: {reason}") for _, t in status[first:]), status
    assert status[-1][1].endswith("state: **safe**\n"), status
    errors = [t for _, _, lv, t in read_rrd(tmp_path / "f.rrd").events if lv == "ERROR"]
    assert any(reason in t for t in errors), errors


def test_every_code_has_its_name_wherever_it_is_shown(virtual_run: dict[str, Any]) -> None:
    """QP paths, QP statuses, deadline reasons and states from the one table
    (maglev_rt.control.codes): each code named in the telemetry legend, README's entity
    table, the plots' legends and the run summary; every event kind the code makes has a
    level and a summary count."""
    import re

    from maglev_rt.control import codes
    from maglev_rt.runtime.session import summarise
    from maglev_rt.services.audit import COUNT_NAMES
    from maglev_rt.services.telemetry_writer import SERIES
    from tools.plot_recording import MISS_LABELS, PATH_LABELS

    legends = {e: names[0] for e, _, names, _ in SERIES}
    readme = (ROOT / "README.md").read_text().splitlines()

    def row(entity: str) -> str:
        return next(ln for ln in readme if ln.startswith("| ") and f"`{entity}`" in
                    ln.split("|")[1])

    tables = {"/qp/path": codes.PATH_CODES, "/qp/status": codes.STATUS_CODES,
              "/qp/miss": dict(enumerate(codes.REASON_NAMES)),
              "/state": dict(enumerate(codes.STATE_NAMES))}
    for entity, table in tables.items():
        for k, name in table.items():
            assert f"{k} {name}" in legends[entity], (entity, k, legends[entity])
            assert f"{k} {name}" in row(entity), (entity, k, row(entity))
    assert set(PATH_LABELS.values()) == {f"{k} {n}" for k, n in codes.PATH_CODES.items()}
    assert set(MISS_LABELS.values()) == {f"{k} {n}" for k, n in
                                         enumerate(codes.REASON_NAMES) if k}
    summ = summarise(virtual_run["session"])
    assert set(summ["qp_paths"]) == set(codes.PATH_NAMES.values())
    assert set(codes.REASON_NAMES[1:]) <= set(summ["fallbacks"])
    assert summ["final_state"] in codes.STATE_NAMES
    made: set[str] = set()
    for f in (ROOT / "maglev_rt").rglob("*.py"):
        src = f.read_text()
        made |= set(re.findall(r'(?:\.note|\._to|append_event)\([^()]*?"([a-z_]+)"', src))
        made |= set(re.findall(r'kind, text = "([a-z_]+)"', src))
        made |= set(re.findall(r'def _to\([^)]*kind: str = "([a-z_]+)"', src))
    assert {"state", "fault", "stop", "fallback", "telemetry", "ctl", "refused"} <= made, made
    assert made <= set(codes.EVENT_LEVELS), made - set(codes.EVENT_LEVELS)
    assert made <= set(COUNT_NAMES), made - set(COUNT_NAMES)


def test_solver_plot_shows_every_path_code(tmp_path: Path) -> None:
    """tools.plot_recording draws every QP path code present (continued and inexact
    included), each named in the legend."""
    from maglev_rt.control.codes import PATH_CODES
    from maglev_rt.services.recording import Recording, Series
    from tools.plot_recording import PATH_LABELS, _ax_codes, pyplot

    codes_ = np.array(sorted(PATH_CODES), dtype=np.float64)
    vals = np.tile(codes_, 3)
    rec = Recording(series={"/qp/path": Series(np.arange(vals.size) * 0.005,
                                               np.arange(vals.size), vals[:, None])})
    _, ax = pyplot().subplots()
    _ax_codes(ax, rec, "/qp/path", PATH_LABELS, ".", "path ")
    labels = [ln.get_label() for ln in ax.get_lines()]
    assert labels == [f"path {PATH_LABELS[int(k)]}" for k in codes_], labels
    for line, k in zip(ax.get_lines(), codes_, strict=True):
        assert np.all(np.asarray(line.get_ydata()) == k) and len(line.get_ydata()) == 3
