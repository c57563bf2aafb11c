"""Every input checked before anything opens: `run` and `check-config` share one validation.

Each bad input is given for real (a config file, a command-line argument) to the
in-process CLI (``maglev_rt.cli.main``) and to the console script: exit 2, every problem
with its key at once, never a traceback, nothing left behind (no socket file, no
recording, no summary). A property test drives the CLI with generated configs and
arguments.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from maglev_rt.cli import main

EXE = Path(sys.executable).with_name("maglev-rt")


@pytest.fixture
def work() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="mrt-in-", dir="/tmp"))  # short: socket paths
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _toml(extra: str, work: Path) -> str:
    return (f'[control]\nsocket_path = "{work / "ctl.sock"}"\n'
            f'[telemetry]\nrecord_dir = "{work / "runs"}"\ngrpc = false\n' + extra)


def _listing(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


def _run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own usage errors
        rc = int(e.code or 0)
    out = capsys.readouterr()
    return rc, out.out + out.err


# (name, config text added, extra arguments, the key the message must name)
BAD = [
    ("prediction_horizon_100000", "[controller]\nprediction_horizon = 100000\n", [],
     "controller.prediction_horizon"),
    ("control_horizon_above_max", "[controller]\nprediction_horizon = 200\ncontrol_horizon = 200\n",
     [], "controller.control_horizon"),
    ("nul_in_socket_path", None, [], "control.socket_path"),
    ("nul_in_record_dir", None, [], "telemetry.record_dir"),
    ("socket_dir_missing", None, [], "control.socket_path"),
    ("record_dir_cannot_be_created", None, [], "telemetry.record_dir"),
    ("record_into_uncreatable_dir", "", ["--record", "/etc/passwd/x/run.rrd"], "--record"),
    ("stats_json_into_uncreatable_dir", "", ["--stats-json", "/proc/nope/s.json"],
     "--stats-json"),
    ("stats_json_is_a_directory", "", ["--stats-json", "/tmp"], "--stats-json"),
    ("duration_inf", "", ["--duration", "inf"], "--duration"),
    ("duration_1e12", "", ["--duration", "1e12"], "--duration"),
    ("duration_nan", "", ["--duration", "nan"], "--duration"),
    ("duration_negative", "", ["--duration", "-1"], "--duration"),
    ("duration_not_a_number", "", ["--duration", "ten"], "--duration"),
    ("virtual_clock_with_a_real_rig", '[hal]\nbackend = "serial"\n', ["--clock", "virtual"],
     "--clock"),
]


def _bad_config(name: str, extra: str | None, work: Path) -> str:
    if extra is not None:
        return _toml(extra, work)
    if name == "nul_in_socket_path":
        return f'[control]\nsocket_path = "{work}/a\\u0000b"\n[telemetry]\nenabled = false\n'
    if name == "nul_in_record_dir":
        return f'[control]\nsocket_path = "{work / "ctl.sock"}"\n[telemetry]\nrecord_dir = "r\\u0000"\n'
    if name == "socket_dir_missing":
        return f'[control]\nsocket_path = "{work}/no/such/ctl.sock"\n'
    assert name == "record_dir_cannot_be_created"
    return (f'[control]\nsocket_path = "{work / "ctl.sock"}"\n'
            '[telemetry]\nrecord_dir = "/etc/passwd/runs"\n')


@pytest.mark.parametrize(("name", "extra", "args", "key"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_exits_2_with_its_key_and_leaves_nothing(
        name: str, extra: str | None, args: list[str], key: str, work: Path,
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = work / "cfg.toml"
    cfg.write_text(_bad_config(name, extra, work))
    monkeypatch.chdir(work)
    before = _listing(work)
    rc, out = _run_cli(["run", "--config", str(cfg), "--quiet", *args,
                        *(["--duration", "1"] if "--duration" not in args else [])], capsys)
    assert rc == 2, out
    assert key in out and "Traceback" not in out, out
    assert _listing(work) == before  # no socket file, no recording, no summary
    if not args or key.startswith(("controller", "control.", "telemetry")):
        rc, out = _run_cli(["check-config", str(cfg)], capsys)  # the same verdict
        assert rc == 2 and key in out, out
        assert _listing(work) == before


def test_every_problem_of_file_and_arguments_at_once(work: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    cfg = work / "cfg.toml"
    cfg.write_text(f'[controller]\nprediction_horizon = 100000\n[control]\n'
                   f'socket_path = "{work}/a\\u0000b"\n')
    rc, out = _run_cli(["run", "--config", str(cfg), "--duration", "inf", "--stats-json",
                        "/etc/passwd/s.json"], capsys)
    assert rc == 2
    for key in ("controller.prediction_horizon", "control.socket_path", "--duration",
                "--stats-json"):
        assert key in out, out


def test_bad_inputs_through_the_console_script(work: Path) -> None:
    """The same through the installed ``maglev-rt`` (a real process): exit 2, the key, no
    traceback, nothing left behind."""
    cfg = work / "cfg.toml"
    cfg.write_text("\ufeff" + _toml("[controller]\nprediction_horizon = 100000\n", work))
    before = _listing(work)
    for args, key in ((["--duration", "inf"], "--duration"),
                      (["--duration", "1e12"], "--duration"),
                      (["--record", str(work / "f" / "x.rrd")], "prediction_horizon")):
        r = subprocess.run([str(EXE), "run", "--config", str(cfg), *args], cwd=work,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stdout + r.stderr
        assert key in r.stderr and "Traceback" not in r.stderr + r.stdout
        assert _listing(work) == before


def test_utf8_bom_is_accepted(work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = work / "bom.toml"
    cfg.write_bytes(b"\xef\xbb\xbf[controller]\nprediction_horizon = 30\n")
    rc, out = _run_cli(["check-config", str(cfg)], capsys)
    assert rc == 0 and "prediction_horizon = 30" in out, out


def test_missing_record_and_stats_directories_are_created(
        work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = work / "cfg.toml"
    cfg.write_text(_toml("", work))
    rec, stats = work / "a" / "b" / "run.rrd", work / "c" / "d" / "s.json"
    rc, out = _run_cli(["run", "--config", str(cfg), "--clock", "virtual", "--duration", "0.5",
                        "--record", str(rec), "--stats-json", str(stats)], capsys)
    assert rc == 0, out
    assert rec.stat().st_size > 0
    assert json.loads(stats.read_text())["telemetry"]["dropped_rows"] == 0


# ----------------------------------------------------------------------------- property
_text = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
_value = st.one_of(st.integers(-10, 10**6), st.floats(allow_nan=False, allow_infinity=False),
                   st.booleans(), _text)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (JSON escapes are TOML escapes)
    if isinstance(v, float):
        return repr(v) if "e" in repr(v) or "." in repr(v) else f"{v}.0"
    return str(v)


KEYS = ["controller.prediction_horizon", "controller.control_horizon", "controller.rho",
        "controller.solver", "loop.period_s", "safety.stale_timeout_s", "reference.repeat",
        "control.socket_path", "telemetry.record_dir", "telemetry.ring_capacity",
        "hal.backend", "estimator.kind", "controller.horizn"]


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(entries=st.dictionaries(st.sampled_from(KEYS), _value, max_size=4),
       duration=st.one_of(st.none(), st.sampled_from(["0.2", "inf", "-1", "nan", "1e12",
                                                       "x", "0"])),
       bom=st.booleans(), garbage=st.sampled_from(["", "[[", "x = \n", "= 1\n"]),
       record=st.sampled_from([None, "/etc/passwd/r.rrd", "REC"]),
       stats=st.sampled_from([None, "/proc/nope/s.json", "STATS", "/tmp"]))
def test_cli_never_tracebacks_on_generated_input(
        entries: dict[str, Any], duration: str | None, bom: bool, garbage: str,
        record: str | None, stats: str | None, capsys: pytest.CaptureFixture[str]) -> None:
    d = Path(tempfile.mkdtemp(prefix="mrt-p-", dir="/tmp"))
    try:
        tables: dict[str, list[str]] = {"control": [f'socket_path = "{d / "c.sock"}"'],
                                        "telemetry": ["enabled = false"]}
        for k, v in entries.items():
            table, key = k.rsplit(".", 1)
            tables.setdefault(table, []).append(f"{key} = {_toml_value(v)}")
        text = "".join(f"[{t}]\n" + "\n".join(dict.fromkeys(lines)) + "\n"
                       for t, lines in tables.items()) + garbage
        cfg = d / "cfg.toml"
        cfg.write_bytes(("\ufeff" if bom else "").encode() + text.encode())
        argv = ["run", "--config", str(cfg), "--clock", "virtual", "--quiet"]
        argv += ["--duration", duration if duration is not None else "0.2"]
        if record is not None:
            argv += ["--record", str(d / "r" / "x.rrd") if record == "REC" else record]
        if stats is not None:
            argv += ["--stats-json", str(d / "s" / "s.json") if stats == "STATS" else stats]
        for args in (argv, ["check-config", str(cfg)]):
            rc, out = _run_cli(args, capsys)
            assert rc in (0, 2, 3, 4), (rc, out)
            assert "Traceback" not in out, out
            if rc == 2:
                assert not (d / "c.sock").exists()
                assert not (d / "r" / "x.rrd").exists() and not (d / "s" / "s.json").exists()
    finally:
        shutil.rmtree(d, ignore_errors=True)
