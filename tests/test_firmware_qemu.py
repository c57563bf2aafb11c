"""The rig's ARM firmware executed: ``make -C firmware qemu`` (the core unchanged on QEMU's
netduinoplus2, an STM32F405, with the simulated plant) run by ``tools/qemu_rig.py``, and the
daemon flying it over a pty: the HIL tests of the host build (tests/test_firmware.py)
against the Cortex-M4 machine code.

QEMU runs under SCHED_FIFO 70 where permitted (the launcher's default): on a loaded
machine at normal priority its timer wake-ups and the bytes' delivery come late enough
for the daemon's 50 ms rig watchdog and its stale-sample timeout to fire.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_firmware import (
    EXE,
    ROOT,
    TRACKING,
    assert_both_ends_agree,
    make,
    rig_after_the_trip,
    rig_latency,
)
from tests.test_hil import (
    run_daemon,
    serial_config,
    sigkill_daemon_until_the_trip,
    sim_reference,  # noqa: F401 (a fixture)
    start_serial_rig,
    stop,
    watchdog_trip,
)

pytestmark = pytest.mark.requires("make", "arm-none-eabi-gcc", "qemu-system-arm")


@pytest.fixture(scope="module")
def fw_qemu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    b = tmp_path_factory.mktemp("fw-qemu")
    r = make("qemu", b)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "-Werror" in r.stdout and "boards/stm32_link.c" in r.stdout
    return b / "qemu.elf"


def start_qemu(elf: Path, *flags: str) -> tuple[subprocess.Popen[str], str]:
    return start_serial_rig([sys.executable, "-m", "tools.qemu_rig", "--kernel", str(elf),
                             *flags], "the QEMU rig printed no URL")


def qemu_pid(rig: subprocess.Popen[str]) -> int:
    """QEMU's pid, from the launcher's stderr line printed right after the URL (read without
    select: the text wrapper may already hold it)."""
    assert rig.stderr is not None
    for line in rig.stderr:
        m = re.search(r"qemu-system-arm pid (\d+) under", line)
        if m:
            return int(m[1])
    raise AssertionError("the launcher ended without naming QEMU's pid")


def test_daemon_levitates_the_arm_firmware_under_qemu(fw_qemu: Path, tmp_path: Path,
                                                     sim_reference: dict) -> None:  # noqa: F811
    rig, port = start_qemu(fw_qemu)
    try:
        code, d, out = run_daemon(serial_config(tmp_path, port, TRACKING), tmp_path, 2.5)
    finally:
        err = stop(rig)
    assert code == 0, out + err
    assert rig.returncode == 0, err
    assert d["faults"] == [] and d["final_state"] == "safe"
    # the bound of the Python emulator's HIL test (tests/test_hil.py): the same tracking as
    # the simulated rig in virtual time, within what real-time jitter and the link cost
    rms, rms_sim = d["rms_tracking_error_v"], sim_reference["rms_tracking_error_v"]
    assert rms < 1.5 * rms_sim + 0.002, (rms, rms_sim)
    assert d["clock_source"] == "rig" and d["device"]["rig_watchdog_ms"] == 50
    assert "fw-qemu: config: watchdog 50 ms" in err
    assert d["device"]["frames_ok"] > 400 and d["device"]["rejected_bad_crc"] == 0
    assert "while armed" not in err, err  # the daemon disarmed the rig before it left
    lat = rig_latency(err)
    assert lat["count"] > 400 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert_both_ends_agree(d, lat)  # every command paired with its sample, on both ends
    late = re.search(r"tick_late_us p50 (\d+) p99 (\d+) max (\d+) \((\d+) ticks", err)
    assert late and int(late[4]) > 2000, err  # 1 ms ticks for the whole run
    print(json.dumps({"qemu": {"rms_v": rms, "rig_us": lat,
                               "daemon_us": d["sample_to_command_us"],
                               "tick_late_us": [int(late[i]) for i in (1, 2, 3)]},
                      "simulated_rms_v": rms_sim}))


def test_sigkilled_daemon_leaves_the_qemu_rig_coil_safe_within_the_watchdog(
        fw_qemu: Path, tmp_path: Path) -> None:
    rig, port = start_qemu(fw_qemu)  # boots with 100 ms; the daemon configures 50 ms
    try:
        # QEMU's ticks jitter (up to ~5 ms at normal priority): the tracking test's stale
        # timeout, so the daemon is still flying when it is killed
        line, t_kill, t_trip = sigkill_daemon_until_the_trip(rig, port, tmp_path,
                                                             "the QEMU firmware", TRACKING)
        state = rig_after_the_trip(port)
    finally:
        stop(rig)
    after_ms, coil_v = watchdog_trip(line)
    # the configured 50 ms + one 1 ms tick + how late the emulated tick runs (the host
    # build's allowance)
    assert 50.0 <= after_ms <= 50.0 + 5.0 + 1.0  # reported in 0.1 ms: 50.0 is >= 49.95
    assert coil_v == -3.0
    assert t_trip - t_kill < 1.0
    assert state.watchdog_tripped and state.u_applied_v == pytest.approx(-3.0)


def test_killed_qemu_drives_the_daemon_safe(fw_qemu: Path, tmp_path: Path) -> None:
    rig, port = start_qemu(fw_qemu)
    pid = qemu_pid(rig)
    stats = tmp_path / "stats.json"
    daemon = subprocess.Popen([*EXE, "run", "--config", str(serial_config(tmp_path, port)),
                               "--duration", "30", "--quiet", "--stats-json", str(stats)],
                              cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(1.5)
        assert daemon.poll() is None
        os.kill(pid, signal.SIGKILL)
        out, _ = daemon.communicate(timeout=20)
    finally:
        if daemon.poll() is None:
            daemon.kill()
        err = stop(rig)
    assert daemon.returncode == 4, out
    # the launcher closes the pty when QEMU goes: a lost link, or stale data if the daemon's
    # stale timeout runs out first (QEMU killed between two samples, the launcher slower)
    assert re.search(r"faults: (link lost: serial: |stale data)", out), out
    d = json.loads(stats.read_text())
    assert d["final_state"] == "safe" and d["faults"][0].startswith(
        ("link lost: serial: ", "stale data")), d["faults"]
    # the launcher saw QEMU go and ended with it (closing the pty)
    assert rig.returncode == 1 and "ended on its own" in err, err


def test_corrupted_frames_from_the_qemu_rig_are_counted_and_survived(
        fw_qemu: Path, tmp_path: Path, sim_reference: dict) -> None:  # noqa: F811
    rig, port = start_qemu(fw_qemu, "--corrupt-rate", "0.05", "--seed", "3")
    try:
        code, d, out = run_daemon(serial_config(tmp_path, port, TRACKING), tmp_path, 2.5)
    finally:
        err = stop(rig)
    assert code == 0, out + err
    rejected = sum(v for k, v in d["device"].items() if k.startswith("rejected_"))
    assert rejected > 5 and d["device"]["rejected_bad_crc"] > 0, d["device"]
    assert d["device"]["seq_lost"] > 0  # a corrupted SAMPLE is a lost one
    assert d["faults"] == []
    assert re.search(r"[1-9]\d* frames corrupted", err), err
    assert d["rms_tracking_error_v"] < 1.5 * sim_reference["rms_tracking_error_v"] + 0.003
