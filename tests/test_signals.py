"""Stop signals at every phase of a real ``maglev-rt run`` (real clock, real signals).

SIGINT, SIGTERM and SIGHUP are the same normal stop: whatever the moment (before the device
opens, while capturing the sphere from its support, running, landing) the run ends in the
safe state with exit 0, its stats written, its socket removed. A second stop while landing
skips to the ramp. Phases are found through the control socket, never by sleeping.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from maglev_rt import cli
from maglev_rt.services.control_client import ControlSocketError, request
from tests.test_cli import ROOT, start, wait_for, write_config

ON_SUPPORT = "[hal.sim]\ninitial_y_v = 2.5\n"


def state_of(sock: Path) -> str:
    try:
        reply = request(sock, {"cmd": "status"}, timeout_s=5.0)
    except ControlSocketError:
        return "gone"
    return str(reply.get("status", {}).get("state", "?"))


def wait_state(sock: Path, want: str, timeout_s: float = 30.0) -> None:
    t_end = time.monotonic() + timeout_s
    seen = ""
    while (seen := state_of(sock)) != want:
        assert time.monotonic() < t_end, f"state {want!r} never reached (last {seen!r})"
        time.sleep(0.02)


def finish(p: subprocess.Popen[str], tmp: Path) -> tuple[str, dict[str, Any]]:
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0, out
    assert not (tmp / "ctl.sock").exists(), "socket left behind"
    return out, json.loads((tmp / "stats.json").read_text())


def run_args(tmp: Path) -> tuple[str, ...]:
    return ("--duration", "60", "--quiet", "--stats-json", str(tmp / "stats.json"))


def test_sighup_while_running_lands_and_exits_0_with_the_terminal_gone(tmp_path: Path) -> None:
    p = start(write_config(tmp_path), *run_args(tmp_path))
    try:
        wait_for(tmp_path / "ctl.sock")
        wait_state(tmp_path / "ctl.sock", "running")
        assert p.stdout is not None
        p.stdout.close()  # the terminal is gone: every later print fails
        p.send_signal(signal.SIGHUP)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0
    assert not (tmp_path / "ctl.sock").exists()
    d = json.loads((tmp_path / "stats.json").read_text())
    assert d["stop_reason"] == "signal SIGHUP" and d["final_state"] == "safe" and not d["faults"]
    ev = d["events"]
    assert any("running->landing: stop: signal SIGHUP" in e for e in ev)
    assert any("landing->ramp_down: landed" in e for e in ev)
    assert "coil at safe value -3.0 V" in ev[-1]


def test_sigterm_before_the_device_opens_ends_safe_and_exits_0(tmp_path: Path) -> None:
    p = start(write_config(tmp_path), *run_args(tmp_path))
    try:
        # the control socket is bound first, then the session, the telemetry writer and
        # only then the device: a signal now comes while the daemon is setting up
        wait_for(tmp_path / "ctl.sock")
        p.send_signal(signal.SIGTERM)
        out, d = finish(p, tmp_path)
    finally:
        if p.poll() is None:
            p.kill()
    assert d["stop_reason"] == "signal SIGTERM" and not d["faults"]
    assert d["final_state"] in ("safe", "not_started")
    assert "running->landing" not in out  # it never flew


def test_sigint_while_capturing_from_the_support_ends_safe_and_exits_0(tmp_path: Path) -> None:
    p = start(write_config(tmp_path, ON_SUPPORT), *run_args(tmp_path))
    try:
        wait_for(tmp_path / "ctl.sock")
        wait_state(tmp_path / "ctl.sock", "capturing")
        p.send_signal(signal.SIGINT)
        _, d = finish(p, tmp_path)
    finally:
        if p.poll() is None:
            p.kill()
    assert d["stop_reason"] == "signal SIGINT" and d["final_state"] == "safe" and not d["faults"]
    assert any("capturing->ramp_down: stop: signal SIGINT" in e
               or "capturing->landing: stop: signal SIGINT" in e for e in d["events"])


def test_second_sigterm_while_landing_skips_to_the_ramp(tmp_path: Path) -> None:
    p = start(write_config(tmp_path), *run_args(tmp_path))
    sock = tmp_path / "ctl.sock"
    try:
        wait_for(sock)
        wait_state(sock, "running")
        p.send_signal(signal.SIGTERM)
        wait_state(sock, "landing")
        p.send_signal(signal.SIGTERM)
        _, d = finish(p, tmp_path)
    finally:
        if p.poll() is None:
            p.kill()
    ev = d["events"]
    assert any("running->landing: stop: signal SIGTERM" in e for e in ev)
    assert any("landing->ramp_down: stop: signal SIGTERM (second stop while landing" in e
               for e in ev), ev
    assert not any("landed" in e for e in ev) and d["final_state"] == "safe"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_signal_before_the_device_opens_opens_nothing_and_exits_0(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sig: signal.Signals) -> None:
    """In-process, at a deterministic moment: the signal arrives while the configuration
    loads. The configured device would fail loudly (exit 3) if it were opened."""
    cfg = write_config(tmp_path, '[hal]\nbackend = "daq"\n'
                       '[hal.daq]\ndevice = "/dev/nonexistent-comedi"\n')
    load = cli._load

    def load_then_signal(path: str | None, device: str | None = None) -> Any:
        out = load(path, device)
        os.kill(os.getpid(), sig)  # a real signal to this process, handled right here
        return out

    monkeypatch.setattr(cli, "_load", load_then_signal)
    old = signal.getsignal(sig)
    stats = tmp_path / "stats.json"
    rc = cli.main(["run", "--config", str(cfg), "--stats-json", str(stats)])
    assert rc == 0
    assert signal.getsignal(sig) == old  # handlers restored
    d = json.loads(stats.read_text())
    assert d["final_state"] == "not_started" and d["stop_reason"] == f"signal {sig.name}"
    assert not (tmp_path / "ctl.sock").exists()


def test_real_rig_start_procedure_is_documented() -> None:
    text = (ROOT / "README.md").read_text()
    assert "Starting the real rig" in text and "safety.start" in text
