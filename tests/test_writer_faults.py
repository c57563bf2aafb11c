"""Telemetry that cannot hurt, and a daemon whose processes ignore the working directory.

Each fault is injected for real: a writer process that never answers, a file system that
fills up mid-run (a 512 KiB tmpfs) or before the writer's first flush (a tmpfs just larger
than a recording's static prefix), stdlib-named modules in the working directory.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import maglev_rt.services.telemetry as telemetry
from maglev_rt.cli import main
from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.session import build_session
from maglev_rt.services.recording import read_recording
from maglev_rt.services.rrd_files import check_rrd
from maglev_rt.services.telemetry_writer import RerunWriter

EXE = Path(sys.executable).with_name("maglev-rt")


@pytest.fixture
def work() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="mrt-tf-", dir="/tmp"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _cfg(work: Path, extra: str = "") -> Path:
    p = work / "cfg.toml"
    p.write_text(f'[control]\nsocket_path = "{work / "ctl.sock"}"\n'
                 f'[telemetry]\nrecord_dir = "{work / "runs"}"\ngrpc = false\n{extra}')
    return p


def _cycles_in(path: Path) -> np.ndarray:
    from rerun.chunk import RrdReader

    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file cut back after a write error has no footer
        r = RrdReader(str(path))
        for ch in r.stream(store=r.recordings()[0]).filter(content="/plot/y",
                                                           has_timeline="cycle"):
            out.append(ch.to_record_batch().column("cycle").to_numpy())
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


def test_writer_that_does_not_start_is_a_warning_and_counted_loss(
        work: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """The writer process starts but never answers (a real child that sleeps): after
    ``writer_start_timeout_s`` the daemon warns, opens the device, runs normally (exit 0)
    and counts every row as dropped."""
    monkeypatch.setattr(telemetry, "_CHILD_BOOT", "import time; time.sleep(600)")
    opened: list[str] = []
    import maglev_rt.runtime.session as session_mod

    real_build = session_mod.build_session

    def build(*a: Any, **k: Any) -> Any:
        opened.append(capsys.readouterr().err)  # what was printed before the device opened
        return real_build(*a, **k)

    monkeypatch.setattr(session_mod, "build_session", build)
    cfg = _cfg(work, "writer_start_timeout_s = 1.0\n")
    stats = work / "s.json"
    rc = main(["run", "--config", str(cfg), "--duration", "1", "--quiet",
               "--stats-json", str(stats)])
    assert rc == 0
    assert "telemetry writer process did not start" in opened[0]  # warned before the device
    summ = json.loads(stats.read_text())
    tel = summ["telemetry"]
    assert tel["sent_rows"] == 0 and tel["dropped_rows"] == summ["cycles"] > 150, tel
    assert "did not start" in tel["last_error"]
    assert summ["final_state"] == "safe" and summ["faults"] == []


@contextlib.contextmanager
def _tmpfs(size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` (``mount -o size=...``) to fill up; skips without root."""
    d = Path(tempfile.mkdtemp(prefix="mrt-full-", dir="/tmp"))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        d.rmdir()
        pytest.skip(f"cannot mount a tmpfs to fill up (needs root): {r.stderr.strip()}")
    try:
        yield d
    finally:
        if subprocess.run(["umount", str(d)], check=False).returncode != 0:
            subprocess.run(["umount", "-l", str(d)], check=False)  # busy: detach it anyway
        with contextlib.suppress(OSError):
            d.rmdir()


@pytest.fixture
def tiny_fs() -> Iterator[Path]:
    with _tmpfs("512k") as d:
        yield d


def test_disk_full_mid_run_counts_lost_rows_and_the_file_stays_readable(
        work: Path, tiny_fs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The recording's file system fills up mid-run: the run goes on (exit 0), the rows
    that missed the file are counted as lost in the summary (and announced), and the file
    is cut back to its last complete write: it reads back, every row in it intact.

    ``ring_capacity = 256`` bounds a batch at 256 rows (about 100 kB; the virtual loop waits
    for the writer instead of dropping): with the default 4096, the first batch of a fast
    run (1.6 MB) could be bigger than the free space left after the file's prefix, and the
    file would then hold no row at all (that case is the next test's)."""
    rec, stats = tiny_fs / "run.rrd", work / "s.json"
    rc = main(["run", "--config", str(_cfg(work, "ring_capacity = 256\n")), "--clock",
               "virtual", "--duration", "30", "--record", str(rec), "--stats-json", str(stats)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    summ = json.loads(stats.read_text())
    tel = summ["telemetry"]
    assert tel["lost_rows"] > 0 and tel["dropped_rows"] == 0, tel
    assert tel["sent_rows"] == summ["cycles"]
    assert tel["recorded_rows"] + tel["lost_rows"] == tel["sent_rows"], tel
    assert "no space left" in tel["last_error"]
    assert "lost to a write error" in out.out and "no space left" in out.err
    cycles = _cycles_in(rec)
    assert 0 < len(cycles) == tel["recorded_rows"], (len(cycles), tel)
    np.testing.assert_array_equal(cycles, np.arange(len(cycles)))


def _prefix_bytes(cfg_path: Path, work: Path) -> int:
    """The size of a recording's readable prefix (header, blueprint, static data) for the
    configuration ``cfg_path``, as the daemon's writer starts a file."""
    from maglev_rt.config import load_config

    probe = work / "probe.rrd"
    w = RerunWriter(telemetry.Telemetry(cfg=load_config(cfg_path), record_path=probe,
                                        grpc=False, connect_url="", virtual=True).writer_spec())
    (w.file_rec or w.rec).flush(timeout_sec=30.0)
    size = probe.stat().st_size
    w.close()
    return size


def test_disk_full_before_the_first_flush_leaves_a_readable_file(
        work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The file system has room for the recording's header, blueprint and static data but
    not for the model and the first batch of rows, so the disk is full at the writer's
    first periodic flush (as when a busy machine lets a large first batch pile up): the
    file is cut back to that prefix, never to 0 bytes, and reads back (configuration, no
    rows); every row is counted as lost, and the run goes on (exit 0)."""
    cfg = _cfg(work)
    page = 4096
    pages = -(-_prefix_bytes(cfg, work) // page) + 1  # the prefix and at most 8 KiB more
    with _tmpfs(f"{pages * page}") as fs:
        rec, stats = fs / "run.rrd", work / "s.json"
        rc = main(["run", "--config", str(cfg), "--clock", "virtual", "--duration", "5",
                   "--record", str(rec), "--stats-json", str(stats)])
        out = capsys.readouterr()
        assert rc == 0, out.err
        summ = json.loads(stats.read_text())
        tel = summ["telemetry"]
        assert tel["recorded_rows"] == 0, tel  # no row ever reached the file
        assert tel["lost_rows"] == tel["sent_rows"] == summ["cycles"] > 0, tel
        assert tel["dropped_rows"] == 0 and "no space left" in tel["last_error"], tel
        assert "cut back to its last complete write" in tel["last_error"], tel
        assert "lost to a write error" in out.out and "no space left" in out.err
        check_rrd(rec)  # raises RecordingError if not a readable recording
        assert len(_cycles_in(rec)) == 0
        recording = read_recording(rec)
        assert recording.blueprints == 1 and "[telemetry]" in recording.config_toml()


def test_writer_killed_after_disk_full_leaves_the_file_cut_back(tiny_fs: Path) -> None:
    """The disk fills mid-run, then the writer stops answering (``SIGSTOP``) and bytes land
    past the cut (what Rerun's file writer does with its buffer once the cut frees space):
    the daemon kills the writer at close, so the writer's own final cut never runs; the
    daemon cuts the file back to the size the writer reported, and it reads back."""
    cfg = with_overrides(Config(), {"telemetry.ring_capacity": 256})  # ~100 kB batches
    s = build_session(cfg, "virtual", 30.0)
    rec = tiny_fs / "killed.rrd"
    tel = telemetry.Telemetry(s, record_path=rec, grpc=False).start()
    s.run()
    end = time.monotonic() + 60
    while not tel.lost_rows and time.monotonic() < end:  # the writer's report of the cut
        time.sleep(0.05)
    assert tel.lost_rows > 0 and str(rec) in tel._cut_to, (tel.lost_rows, tel._cut_to)
    cut = tel._cut_to[str(rec)]
    assert tel.writer_pid is not None
    os.kill(tel.writer_pid, signal.SIGSTOP)
    try:  # bytes past the cut
        with rec.open("ab") as f:
            f.write(b"\xa5" * 8192)
    except OSError as e:  # the writer got there first (a loaded machine): full again
        assert e.errno == errno.ENOSPC, e
    assert rec.stat().st_size > cut  # bytes past the cut, the test's or the writer's
    summ = tel.close(timeout_s=1.0)
    assert summ["errors"] >= 1, summ
    assert any(w in summ["last_error"] for w in ("did not close", "drain thread")), summ
    assert rec.stat().st_size == cut
    check_rrd(rec)  # raises RecordingError if not a readable recording
    cycles = _cycles_in(rec)
    np.testing.assert_array_equal(cycles, np.arange(len(cycles)))
    assert len(cycles) > 0


def test_disk_full_is_reported_in_events(tiny_fs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same write error, seen from the Rerun side: a ``[telemetry]`` error line goes to
    ``/events`` (the live view still shows it when the file cannot take it)."""
    import rerun as rr

    texts: list[str] = []
    real = rr.TextLog.columns

    def spy(**kw: Any) -> Any:
        texts.extend(kw.get("text", []))
        return real(**kw)

    monkeypatch.setattr(rr.TextLog, "columns", spy)
    s = build_session(Config(), "virtual", 30.0)
    tel = telemetry.Telemetry(s, record_path=tiny_fs / "t.rrd", grpc=False,
                              mode="thread").start()
    s.run()
    transport = tel._transport
    summ = tel.close()
    assert summ["lost_rows"] > 0 and summ["errors"] >= 1
    assert any("[telemetry] recording" in t and "no space left" in t for t in texts), texts
    # the dead file's stream is kept, never collected (its collection may hang; see
    # telemetry._DEAD_STREAMS)
    assert isinstance(transport, telemetry._ThreadTransport) and transport.writer is not None
    assert any(r is transport.writer.file_rec for r in telemetry._DEAD_STREAMS)


def test_virtual_run_records_every_cycle(work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Virtual time: the loop waits for the writer (and a small ring makes it wait often),
    so the recording holds every cycle and nothing is dropped."""
    rec, stats = work / "v.rrd", work / "s.json"
    rc = main(["run", "--config", str(_cfg(work, "ring_capacity = 512\n")), "--clock",
               "virtual", "--duration", "60", "--record", str(rec), "--stats-json", str(stats)])
    assert rc == 0, capsys.readouterr().err
    summ = json.loads(stats.read_text())
    tel = summ["telemetry"]
    assert tel["dropped_rows"] == 0 and tel["lost_rows"] == 0, tel
    assert tel["sent_rows"] == tel["recorded_rows"] == summ["cycles"] > 12_000
    np.testing.assert_array_equal(_cycles_in(rec), np.arange(summ["cycles"]))


@contextlib.contextmanager
def _two_busy_processes() -> Iterator[None]:
    """Two busy loops at the normal priority, one per core of the 2-core machine."""
    busy = [subprocess.Popen(["sh", "-c", "while :; do :; done"]) for _ in range(2)]
    try:
        yield
    finally:
        for p in busy:
            p.kill()
            p.wait(30)


def test_writer_under_two_busy_processes_drops_no_row_and_records_every_event(
        work: Path) -> None:
    """Two busy processes hold both cores for a real-clock run whose telemetry ring holds
    1.3 s of rows (256): the writer, lowered to nice 10 (not ``SCHED_IDLE``, which left it
    no CPU at all: the ring overflowed, the drain thread blocked until the writer was
    killed at close, and the recording lost its rows and events), keeps up; the recording
    holds every cycle and every event of the run, and the writer reported no error."""
    rec, stats = work / "busy.rrd", work / "s.json"
    cfg = _cfg(work, "ring_capacity = 256\n")
    with _two_busy_processes():
        r = subprocess.run([str(EXE), "run", "--config", str(cfg), "--duration", "6",
                            "--quiet", "--record", str(rec), "--stats-json", str(stats)],
                           capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    summ = json.loads(stats.read_text())
    tel = summ["telemetry"]
    assert tel["errors"] == 0 and tel["dropped_rows"] == 0 and tel["lost_rows"] == 0, tel
    assert tel["sent_rows"] == tel["recorded_rows"] == summ["cycles"] > 1000, tel
    np.testing.assert_array_equal(_cycles_in(rec), np.arange(summ["cycles"]))
    texts = [t for *_, t in read_recording(rec).events]
    for what in ("starting -> running", "running -> landing", "ramp_down -> safe"):
        assert any(what in t for t in texts), (what, texts)


STDLIB_SHADOWS = ("bisect", "pickle", "struct", "select", "random", "json", "socket",
                  "threading", "typing", "numbers", "signal", "rerun", "numpy")


def test_shadowing_stdlib_module_in_cwd_is_never_imported(work: Path) -> None:
    """``bisect.py`` and friends in the working directory of ``maglev-rt run``: each would
    leave a marker and fail loudly if any process of the daemon imported it."""
    for name in STDLIB_SHADOWS:
        (work / f"{name}.py").write_text(
            "import pathlib\n"
            f"pathlib.Path(__file__).with_suffix('.imported').write_text('{name}')\n"
            f"raise SystemExit('shadowing module {name} imported')\n")
    cfg = _cfg(work)
    r = subprocess.run([str(EXE), "run", "--config", str(cfg), "--clock", "virtual",
                        "--duration", "5", "--record", str(work / "r.rrd"), "--stats-json",
                        str(work / "s.json")],
                       cwd=work, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not list(work.glob("*.imported")), r.stderr
    tel = json.loads((work / "s.json").read_text())["telemetry"]
    assert tel["sent_rows"] > 1000 and tel["dropped_rows"] == 0, tel
    c = subprocess.run([str(EXE), "ctl", "--config", str(cfg), "status"], cwd=work,
                       capture_output=True, text=True, timeout=60)
    assert c.returncode == 3 and "no maglev-rt daemon" in c.stderr, c.stderr
    assert not list(work.glob("*.imported"))


def test_writer_child_command_is_isolated() -> None:
    cmd = telemetry.child_command(telemetry._CHILD_BOOT, "--reply-fd", "3")
    assert cmd[:3] == [sys.executable, "-I", "-c"]
    code = "import sys; print(sys.path[0] == '', sys.flags.isolated, sys.flags.no_user_site)"
    probe = subprocess.run([*cmd[:2], "-c", code], capture_output=True, text=True, cwd="/tmp")
    assert probe.stdout.split() == ["False", "1", "1"]


def test_a_loss_is_announced_once_whether_heard_of_at_once_or_at_close() -> None:
    """The writer's reports as the drain thread takes them: a file that failed at its first
    flush reports a loss of 0 rows (none sent yet), and the close reports the rows lost
    since; that is one warning, not two. A loss first heard of at close (a run shorter than
    the writer's first flush) is announced then, once."""
    s = build_session(Config(), "virtual", 1.0)
    try:
        for first in (("lost", 0, "no space left on device", "r.rrd", 0), None):
            tel = telemetry.Telemetry(s, record_path=None, grpc=False, mode="thread")
            warned: list[str] = []
            tel.warn = warned.append
            reports = [] if first is None else [first]
            reports.append(("closed", 40, 0, "no space left on device", 0, 40, []))
            tel._reports(reports)
            assert warned == ["telemetry: no space left on device"], (first, warned)
            assert tel.lost_rows == 40 and tel.errors == 1
    finally:
        s.device.close()
