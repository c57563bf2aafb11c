"""Every stop is served and shutdown is bounded (docs/faults.md, "A stuck cycle" and the
writer rows).

Each fault is injected for real, in a daemon of its own: a device whose read blocks forever,
a simulated plant whose step makes one read take minutes, SIGINT into a stuck cycle, a
SIGSTOPped and a SIGKILLed telemetry writer, a closed standard output.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from hal.base import Sample
from hal.sim import SimRig
from maglev_rt.runtime.session import device_options
from maglev_rt.runtime.watchdog import STUCK_MIN_S
from maglev_rt.services.control_client import request
from maglev_rt.services.telemetry import CLOSE_TIMEOUT_S, KILL_WAIT_S

ROOT = Path(__file__).resolve().parents[1]
EXE = Path(sys.executable).with_name("maglev-rt")
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
#: A stuck cycle ends the process within this, s: the watchdog's threshold and one of its
#: wakes, its ramp to the safe value (8 V at 50 V/s) and the shutdown.
STUCK_EXIT_S = STUCK_MIN_S * 1.2 + 8 / 50 + 1.0
#: A stop ends the process within this, s: the landing (at most 3.5 V at 1 V/s plus
#: safety.landing_timeout_s), the ramp, telemetry's close and its kill, 1 s for the rest.
STOP_EXIT_S = 3.5 + 2.0 + 8 / 50 + CLOSE_TIMEOUT_S + KILL_WAIT_S + 1.0


class StuckRig(SimRig):
    """The simulated rig under another name (so the watchdog writes to it), whose read
    blocks forever from the 201st on; writes and the moment it blocks go to ``$STUCK_LOG``."""

    name = "stub"

    def read(self, out: Sample) -> None:
        self.reads = getattr(self, "reads", 0) + 1
        if self.reads > 200:
            self._log(f"stuck {time.monotonic()}")
            threading.Event().wait()
        super().read(out)

    def write(self, u_v: float) -> None:
        super().write(u_v)
        self._log(f"u {u_v!r}")

    def _log(self, line: str) -> None:
        with open(os.environ["STUCK_LOG"], "a") as f:
            f.write(line + "\n")


def stuck_device(cfg: Any, clock: Any) -> StuckRig:
    return StuckRig(**device_options(cfg), now_ns=clock.now_ns)


_STUCK_CHILD = ("import sys, tests.test_stops as t, maglev_rt.runtime.session as s; "
                "s.make_device = t.stuck_device; from maglev_rt.cli import main; "
                "sys.exit(main(sys.argv[1:]))")


def _cfg(tmp_path: Path) -> Path:
    p = tmp_path / "cfg.toml"
    p.write_text(f'[control]\nsocket_path = "{tmp_path / "ctl.sock"}"\n'
                 f'[telemetry]\nrecord_dir = "{tmp_path / "runs"}"\ngrpc = false\n')
    return p


def _stuck_run(tmp_path: Path, sigint: bool) -> tuple[int, float, list[float], dict[str, Any]]:
    """A daemon on :class:`StuckRig`: exit code, seconds from the block (or the SIGINT
    after it) to the exit, the values written, the summary."""
    log, stats = tmp_path / "stuck.log", tmp_path / "s.json"
    p = subprocess.Popen([sys.executable, "-c", _STUCK_CHILD, "run", "--config",
                          str(_cfg(tmp_path)), "--quiet", "--stats-json", str(stats)],
                         cwd=ROOT, env={**ENV, "STUCK_LOG": str(log)},
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 60
        while "stuck" not in (log.read_text() if log.exists() else ""):
            assert p.poll() is None and time.monotonic() < end, p.communicate()[1]
            time.sleep(0.01)
        t0 = float(log.read_text().split("stuck ")[1].split()[0])
        if sigint:
            time.sleep(0.05)
            p.send_signal(signal.SIGINT)
            t0 = time.monotonic()
        rc = p.wait(60)
        took = time.monotonic() - t0
    finally:
        p.kill()
        err = p.communicate()[1]
    lines = log.read_text().split("\n")
    i = next(k for k, line in enumerate(lines) if line.startswith("stuck"))
    u = [float(line[2:]) for line in lines[i:] if line.startswith("u ")]
    assert stats.exists(), err
    assert not (tmp_path / "ctl.sock").exists()
    return rc, took, u, json.loads(stats.read_text())


def _check_stuck(rc: int, u: list[float], summ: dict[str, Any]) -> None:
    assert rc == 4, summ
    assert summ["faults"][0].startswith("cycle stuck: cycle 200 ran for "), summ["faults"]
    assert u and u[-1] == -3.0, u  # ramped to safe_u_v by the watchdog, at the slew limit
    assert all(abs(b - a) <= 50 * 0.005 + 1e-9 for a, b in itertools.pairwise(u)), u
    assert summ["final_state"] == "safe", summ["events"][-5:]


def test_a_device_read_that_blocks_forever_is_ended_by_the_watchdog(tmp_path: Path) -> None:
    """The 201st read never returns: the watchdog finds the cycle stuck, ramps the coil to
    its safe value, and the daemon ends with exit 4, the reason, its stats and no socket."""
    rc, took, u, summ = _stuck_run(tmp_path, sigint=False)
    _check_stuck(rc, u, summ)
    assert STUCK_MIN_S < took < STUCK_EXIT_S, took


def test_sigint_during_a_stuck_cycle_is_served_within_the_bound(tmp_path: Path) -> None:
    """SIGINT to a daemon whose cycle is stuck: its handler cannot reach the loop; the
    watchdog ends the run within :data:`STUCK_EXIT_S` of the signal."""
    rc, took, u, summ = _stuck_run(tmp_path, sigint=True)
    _check_stuck(rc, u, summ)
    assert took < STUCK_EXIT_S, took


_TINY_STEP_CHILD = """
import sys
from maglev_rt.config import Config
from maglev_rt.runtime.session import build_session
s = build_session(Config(), sys.argv[1], 10.0)
s.device._plant.max_step_s = 1e-12  # past any config check: 5e9 RK4 steps per read
s.run()
"""


@pytest.mark.parametrize("clock", ["virtual", "real"])
def test_a_runaway_integration_is_ended_by_the_watchdog(clock: str) -> None:
    """A simulated plant with a 1e-12 s step (one read takes minutes, in C): the watchdog
    ends the run with exit 4 and the reason (the simulated rig is not written)."""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", _TINY_STEP_CHILD, clock], env=ENV,
                       capture_output=True, text=True, timeout=120)
    took = time.monotonic() - t0
    assert r.returncode == 4, r.stderr
    assert re.search(r"maglev-rt: error: cycle stuck: cycle [01] ran for \d+ ms", r.stderr), \
        r.stderr
    assert took < 10 + STUCK_EXIT_S, took  # the interpreter's start and imports included


def _writer_pid(pid: int) -> int:
    """The daemon's writer process once it runs the writer (0 before)."""
    for kid in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        with contextlib.suppress(OSError):
            if b"telemetry_writer" in Path(f"/proc/{kid}/cmdline").read_bytes():
                return int(kid)
    return 0


def _running(p: subprocess.Popen[str], sock: Path) -> None:
    """Wait until the daemon ``p`` is ``running`` (asked on its control socket)."""
    end = time.monotonic() + 120
    while True:
        assert p.poll() is None and time.monotonic() < end, p.communicate()[1]
        with contextlib.suppress(OSError):
            if request(sock, {"cmd": "status"})["status"]["state"] == "running":
                return
        time.sleep(0.1)


def _daemon_with_writer_fault(tmp_path: Path, sig: signal.Signals, at_start: bool = False
                              ) -> tuple[float, str, dict[str, Any]]:
    """A real-clock daemon whose writer gets ``sig`` 1 s into ``running`` (``at_start``:
    as soon as it exists); SIGTERM 1 s later; the seconds from SIGTERM to exit, stderr,
    the summary (after checks that hold for every case)."""
    stats = tmp_path / "s.json"
    p = subprocess.Popen([str(EXE), "run", "--config", str(_cfg(tmp_path)), "--quiet",
                          "--stats-json", str(stats)], env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    writer = 0
    try:
        while not writer:
            assert p.poll() is None, p.communicate()[1]
            writer = _writer_pid(p.pid)
        if not at_start:
            _running(p, tmp_path / "ctl.sock")
            time.sleep(1.0)
        os.kill(writer, sig)
        time.sleep(1.0)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        rc = p.wait(60)
        took = time.monotonic() - t0
    finally:
        p.kill()
        if writer:  # it holds the stderr pipe
            with contextlib.suppress(ProcessLookupError):
                os.kill(writer, signal.SIGKILL)
        err = p.communicate()[1]
    assert rc == 0, err
    assert not (tmp_path / "ctl.sock").exists()
    summ = json.loads(stats.read_text())
    if at_start:
        return took, err, summ
    tel = summ["telemetry"]
    assert tel["sent_rows"] + tel["dropped_rows"] == summ["cycles"], tel
    assert 0 < tel["lost_rows"] == tel["sent_rows"] and tel["recorded_rows"] is None, tel
    assert "never confirmed recorded: counted lost" in err, err
    return took, err, summ


def test_a_sigstopped_writer_does_not_hold_the_exit(tmp_path: Path) -> None:
    """The writer is frozen (SIGSTOP): SIGTERM to exit takes less than
    :data:`STOP_EXIT_S` (the unit's TimeoutStopSec is 20 s), stats written, the rows it
    never confirmed counted lost and warned."""
    took, err, _ = _daemon_with_writer_fault(tmp_path, signal.SIGSTOP)
    assert took < STOP_EXIT_S, took
    assert "drain thread still blocked at close; writer killed" in err, err


def test_a_sigkilled_writer_loses_no_row_uncounted_or_unwarned(tmp_path: Path) -> None:
    """The writer is killed mid-run: a warning and an event at once (``drop_bursts``),
    every later row dropped (counted), the rows sent to it counted lost."""
    took, err, summ = _daemon_with_writer_fault(tmp_path, signal.SIGKILL)
    assert took < STOP_EXIT_S, took
    assert "warning: telemetry: writer lost: [Errno 32] Broken pipe" in err, err
    assert summ["telemetry"]["dropped_rows"] > 0 and summ["event_counts"]["drop_bursts"] >= 1


def test_a_writer_stopped_at_its_start_does_not_hold_a_stop(tmp_path: Path) -> None:
    """The writer is frozen before it is ready (the daemon waits for it up to
    ``telemetry.writer_start_timeout_s``, 60 s): SIGTERM ends the wait and the run at once,
    the device never opened."""
    took, _, summ = _daemon_with_writer_fault(tmp_path, signal.SIGSTOP, at_start=True)
    assert took < 1.0, took
    assert summ["final_state"] == "not_started", summ


def test_run_with_stdout_closed_exits_0_with_its_stats(tmp_path: Path) -> None:
    """``maglev-rt run >&-``, as some service managers start a process: a normal run,
    exit 0, its ``--stats-json`` (before: an AttributeError after the device opened)."""
    stats = tmp_path / "s.json"
    r = subprocess.run(["sh", "-c", 'exec "$0" "$@" >&-', str(EXE), "run", "--config",
                        str(_cfg(tmp_path)), "--duration", "1", "--stats-json", str(stats)],
                       env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(stats.read_text())["cycles"] > 150
    assert not (tmp_path / "ctl.sock").exists()

