"""The capture from rest against the emulator over a pty, on a busy machine: the rig boots
as a real one does (sphere on its support, coil at -3 V), so every run starts with the
capture's ramp at the full slew, and a late sample (the emulator descheduled by the load)
gives the daemon two cycles, two slew steps, in one rig period. The rig lags that ramp at
its own 50 V/s; the daemon's applied-input check allows for the slew
(maglev_rt/runtime/rig_truth.py, the unit cases in tests/test_rig_truth.py)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.test_hil import run_daemon, serial_config, start_emulator, stop

#: Runs, each a capture from rest, under two busy processes.
RUNS = 3
#: The other checks get the limits tests/test_rig_faults.py gives them on this shared
#: machine (a 20 ms stale timeout or a 12 ms sample age ending a run is not this case).
LENIENT = "[safety]\nstale_timeout_s = 0.1\nmax_sample_age_s = 0.05\n"


def deschedule(p: subprocess.Popen[str], done: threading.Event) -> None:
    """What the load does to the emulator, on purpose: stopped 7 ms every 12 ms or so
    (SIGSTOP, SIGCONT) until ``done``; its samples then come late, past the daemon's 2 ms
    grace, and the ramp outruns the rig more often (before the check knew the slew: 3 of
    10 such runs ended with ``rig applies another input``, loaded; the plain load: 1 of
    21)."""
    while not done.wait(0.012):
        p.send_signal(signal.SIGSTOP)
        time.sleep(0.007)
        p.send_signal(signal.SIGCONT)


@pytest.mark.parametrize("descheduled", [False, True], ids=["loaded", "descheduled"])
def test_capture_from_rest_under_load_lands_in_running_every_time(
        tmp_path: Path, descheduled: bool) -> None:
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        for i in range(RUNS):
            run = tmp_path / f"run{i}"
            run.mkdir()
            emu, port = start_emulator()  # boots on its support, coil at -3 V
            done = threading.Event()
            pulser = threading.Thread(target=deschedule, args=(emu, done), daemon=True)
            if descheduled:
                pulser.start()
            try:
                # the capture reaches the first reference value at 5.0 s (0.5 V/s from 2.5 V)
                code, d, out = run_daemon(serial_config(run, port, LENIENT), run, 6.0)
            finally:
                done.set()
                if descheduled:
                    pulser.join()
                    emu.send_signal(signal.SIGCONT)
                err = stop(emu)
            assert code == 0, f"run {i}: {out}{err}"
            assert d["faults"] == [] and d["final_state"] == "safe", (i, d["faults"])
            assert any("capturing->running" in e for e in d["events"]), (i, d["events"])
    finally:
        for p in busy:
            p.kill()
            p.wait()
