"""Recordings that last and read back: numbered files, keep_files, bad files, gaps, formats."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.session import build_session
from maglev_rt.services.rrd_files import (
    RecordingError,
    check_rrd,
    describe_read_error,
    expand,
    part_path,
    prune,
    run_files,
)
from maglev_rt.services.telemetry import Telemetry, free_port
from tools.plot_recording import Series, main, read_recording, with_gaps

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1 s virtual run recorded in one file."""
    tmp = tmp_path_factory.mktemp("small_run")
    s = build_session(Config(), "virtual", 1.0)
    tel = Telemetry(s, record_path=tmp / "run.rrd", grpc=False).start()
    s.run()
    tel.close()
    return tmp / "run.rrd"


def test_part_names_and_run_files(tmp_path: Path) -> None:
    first = tmp_path / "20261215-101500.rrd"
    assert part_path(first, 1) == first
    assert part_path(first, 2).name == "20261215-101500.part-002.rrd"
    assert part_path(first, 1234).name == "20261215-101500.part-1234.rrd"
    for k in (1, 2, 3, 10):
        part_path(first, k).write_bytes(b"x")
    (tmp_path / "20261215-101500-2.rrd").write_bytes(b"x")  # another run
    want = [part_path(first, k) for k in (1, 2, 3, 10)]
    assert run_files(first) == want
    assert run_files(part_path(first, 3)) == want  # any part names the whole run
    assert expand([first, part_path(first, 2)]) == want


def test_keep_files_deletes_the_oldest_first(tmp_path: Path) -> None:
    files = []
    for k in range(5):
        p = tmp_path / f"r{k}.rrd"
        p.write_bytes(b"x")
        os.utime(p, (1000 + k, 1000 + k))
        files.append(p)
    (tmp_path / "notes.txt").write_text("not a recording")
    gone = prune(tmp_path, 2, protect=[files[0]])  # the file being written stays
    assert gone == files[1:4]
    assert sorted(tmp_path.glob("*.rrd")) == [files[0], files[4]]
    assert (tmp_path / "notes.txt").exists() and prune(tmp_path, 0) == []


@pytest.mark.slow
def test_real_clock_run_with_max_file_mb_leaves_numbered_files_read_as_one_run(
        tmp_path: Path) -> None:
    """``telemetry.max_file_mb`` on a real-clock run: several files, each a complete
    recording, that plot_recording reads as one run (every cycle once, in order)."""
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'[control]\nsocket_path = "{tmp_path / "ctl.sock"}"\n'
                   f"[telemetry]\ngrpc_port = {free_port()}\nmax_file_mb = 0.15\n")
    first = tmp_path / "run.rrd"
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "run", "--config", str(cfg),
                        "--duration", "2", "--quiet", "--record", str(first), "--stats-json",
                        str(tmp_path / "s.json")], cwd=tmp_path, env=ENV, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    summ = json.loads((tmp_path / "s.json").read_text())
    files = run_files(first)
    assert len(files) >= 3, files
    assert summ["telemetry"]["record_files"] == [str(f) for f in files]
    for f in files:
        check_rrd(f)  # each part is a complete recording on its own
    rec = read_recording(files)
    y = rec.series["/plot/y"]
    np.testing.assert_array_equal(y.cycle, np.arange(summ["cycles"]))
    assert summ["telemetry"]["sent_rows"] == summ["cycles"]
    ids = {read_recording(f).recording_id for f in files}
    assert ids == {summ["telemetry"]["recording_id"]}  # one recording, split
    assert "/config" in read_recording(files[-1]).static  # every part has the static data
    out = tmp_path / "plots"
    assert main([str(files[1]), "--out", str(out)]) == 0  # any part names the run
    assert "ramp_down -> safe" in (out / "events.txt").read_text()


def test_rotate_s_and_keep_files_bound_the_directory(tmp_path: Path) -> None:
    """``rotate_s`` splits by time; ``keep_files`` keeps the newest files only."""
    runs = tmp_path / "runs"
    runs.mkdir()
    old = runs / "old.rrd"
    old.write_bytes(b"x")
    os.utime(old, (1000, 1000))
    cfg = with_overrides(Config(), {"telemetry.rotate_s": 0.05, "telemetry.keep_files": 3,
                                    "telemetry.max_file_mb": 0.0})
    s = build_session(cfg, "virtual", 3.0)
    tel = Telemetry(s, record_path=runs / "r.rrd", grpc=False, drain_interval_s=0.01,
                    mode="thread")
    tel.start()
    read = s.device.read

    def slow_read(sample: object) -> None:  # the run lasts long enough to split often
        time.sleep(0.0005)
        read(sample)  # type: ignore[arg-type]

    s.device.read = slow_read  # type: ignore[method-assign]
    s.run()
    summ = tel.close()
    files = summ["record_files"]
    assert len(files) >= 4, files  # it split
    left = sorted(runs.glob("*.rrd"))
    assert len(left) == 3 and not old.exists()  # bounded, the oldest went first
    assert set(map(str, left)) == set(files[-3:])
    y = read_recording(run_files(Path(files[-1]))).series["/plot/y"]
    assert y.cycle[-1] == s.stats.count - 1 and np.all(np.diff(y.cycle) == 1)


@pytest.mark.parametrize("damage", ["truncated", "corrupt", "not an rrd", "empty"])
def test_bad_recording_is_one_clear_line_and_exit_2(small_run: Path, tmp_path: Path,
                                                    damage: str) -> None:
    data = small_run.read_bytes()
    bad = tmp_path / "bad.rrd"
    if damage == "truncated":
        bad.write_bytes(data[: len(data) // 3])
    elif damage == "corrupt":
        b = bytearray(data)
        for i in range(2000, len(b), 997):
            b[i] ^= 0xFF
        bad.write_bytes(bytes(b))
    elif damage == "not an rrd":
        bad.write_text("hello\n" * 100)
    else:
        bad.write_bytes(b"")
    with pytest.raises(RecordingError, match=str(bad)):
        check_rrd(bad)
    for cmd in ([sys.executable, "-m", "tools.plot_recording", str(bad), "--out",
                 str(tmp_path / "p")],
                [sys.executable, "-m", "maglev_rt.cli", "view", "--rrd", str(bad)]):
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (cmd, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(bad) in lines[0], r.stderr
        assert "Traceback" not in r.stderr and r.stdout == ""
        word = {"truncated": "truncated", "corrupt": "corrupt", "not an rrd": "not a Rerun",
                "empty": "truncated"}[damage]
        assert word in lines[0], lines[0]
    assert not (tmp_path / "p").exists()  # nothing written


def test_missing_rows_are_gaps_in_the_lines() -> None:
    s = Series(np.array([0.0, 0.005, 0.02, 0.025]), np.array([0, 1, 4, 5]),
               np.array([[1.0], [2.0], [3.0], [4.0]]))
    t, v = with_gaps(s)
    assert np.isnan(t[2]) and np.isnan(v[2, 0]) and len(t) == 5
    np.testing.assert_array_equal(v[[0, 1, 3, 4], 0], [1, 2, 3, 4])


@pytest.mark.parametrize("fmt", ["svg", "pdf"])
def test_plots_in_svg_and_pdf(small_run: Path, tmp_path: Path, fmt: str) -> None:
    assert main([str(small_run), "--out", str(tmp_path), "--format", fmt]) == 0
    for name in ("gap", "coil", "timing", "solver"):
        head = (tmp_path / f"{name}.{fmt}").read_bytes()[:200]
        assert (b"<svg" in head or b"<?xml" in head) if fmt == "svg" else head[:5] == b"%PDF-"
    svg = (tmp_path / "solver.svg").read_text() if fmt == "svg" else ""
    if fmt == "svg":  # every code present in the run is named in the legend
        assert "no controller ran" in svg and "0 warm" in svg
        assert "QP budget" in (tmp_path / "timing.svg").read_text()


@pytest.mark.parametrize(("reader_says", "word"), [
    ("Failed to decode frame: Message payload (start 145415, length 13522) exceeds file size "
     "(148064)", "truncated"),
    ("Failed to decode frame: file too small to be an RRD", "truncated"),
    # a flipped byte in the footer's offset (CI, b2fd108): it points past the end, no cut does
    ("Failed to decode frame: RrdFooter payload span (start 4278538793, length 94955) exceeds "
     "file size (443700)", "corrupt"),
    ("Failed to decode frame: Message payload (start 9000000, length 10) exceeds file size "
     "(443700)", "corrupt"),
    ("CRC check failed: expected 5b78fee7 but got 01744f4f", "corrupt"),
])
def test_read_errors_are_named_truncated_or_corrupt(reader_says: str, word: str) -> None:
    assert describe_read_error(RuntimeError(reader_says)).startswith(word)
