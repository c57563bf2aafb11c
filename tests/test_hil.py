"""Hardware in the loop without hardware: the daemon and the rig emulator as two real
processes over a pty (serial protocol), and over python-can's virtual bus (CAN protocol,
emulator in a thread). SocketCAN is absent on these machines; its test skips."""

from __future__ import annotations

import json
import re
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.session import build_session, summarise

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "maglev_rt.cli"]
PROFILE = '[reference]\nprofile = [{t_s = 0.0, r_v = 0.0}, {t_s = 1.0, r_v = 0.2}]\n'


def start_serial_rig(cmd: list[str], silent: str) -> tuple[subprocess.Popen[str], str]:
    """Start a rig process that prints its pty as ``serial:///dev/pts/N`` first; the
    process and the device path (``silent``: the assertion message if it prints none)."""
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    assert p.stdout is not None
    ready, _, _ = select.select([p.stdout], [], [], 20.0)
    assert ready, silent
    line = p.stdout.readline().strip()
    m = re.match(r"serial://(/\S+)$", line)
    assert m, line
    return p, m[1]


def start_emulator(*flags: str) -> tuple[subprocess.Popen[str], str]:
    return start_serial_rig([*EXE, "emulate", *flags], "the emulator printed no device path")


#: The emulator boots as a rig does (sphere on its support, coil off); the tracking tests
#: compare with a run that starts levitating at y = 0, so their rig does too.
LEVITATING = ("--initial-y-v", "0")


def stop(p: subprocess.Popen[str]) -> str:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=20)
    return err


def serial_config(tmp: Path, port: str, extra: str = "") -> Path:
    cfg = tmp / "hil.toml"
    cfg.write_text(f'[hal]\nbackend = "serial"\n[hal.serial]\nport = "{port}"\n'
                   f'[control]\nsocket_path = "{tmp / "ctl.sock"}"\n'
                   "[telemetry]\nenabled = false\n" + PROFILE + extra)
    return cfg


def run_daemon(cfg: Path, tmp: Path, duration_s: float) -> tuple[int, dict, str]:
    stats = tmp / "stats.json"
    r = subprocess.run([*EXE, "run", "--config", str(cfg), "--duration", str(duration_s),
                        "--quiet", "--stats-json", str(stats)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    d = json.loads(stats.read_text()) if stats.exists() else {}
    return r.returncode, d, r.stdout + r.stderr


@pytest.fixture(scope="module")
def sim_reference() -> dict:
    """The same profile on the simulated backend in virtual time: the yardstick."""
    cfg = with_overrides(Config(), {"reference.profile": [{"t_s": 0.0, "r_v": 0.0},
                                                          {"t_s": 1.0, "r_v": 0.2}]})
    s = build_session(cfg, "virtual", 2.5)
    s.run()
    return summarise(s)


def test_serial_hil_tracks_the_step_like_the_simulated_rig(tmp_path: Path,
                                                           sim_reference: dict) -> None:
    emu, port = start_emulator(*LEVITATING)
    try:
        code, d, out = run_daemon(serial_config(tmp_path, port), tmp_path, 2.5)
    finally:
        err = stop(emu)
    assert code == 0, out + err
    assert d["faults"] == [] and d["final_state"] == "safe"
    rms_hil, rms_sim = d["rms_tracking_error_v"], sim_reference["rms_tracking_error_v"]
    # the same tracking, within what real-time jitter and the transport delay cost
    assert rms_hil < 1.5 * rms_sim + 0.002, (rms_hil, rms_sim)
    assert d["device"]["frames_ok"] > 400
    # the daemon disarms the rig before it exits; a trip after that (the daemon is gone)
    # is the watchdog doing its job, a trip while armed would be a stall of the daemon
    assert "while armed" not in err, err


def test_corrupted_frames_are_counted_and_dropped(tmp_path: Path, sim_reference: dict) -> None:
    emu, port = start_emulator(*LEVITATING, "--corrupt-rate", "0.05", "--seed", "3")
    try:
        code, d, out = run_daemon(serial_config(tmp_path, port), tmp_path, 2.5)
    finally:
        err = stop(emu)
    assert code == 0, out + err
    rejected = sum(v for k, v in d["device"].items() if k.startswith("rejected_"))
    assert rejected > 5 and d["device"]["rejected_bad_crc"] > 0, d["device"]
    assert d["faults"] == []
    assert d["rms_tracking_error_v"] < 1.5 * sim_reference["rms_tracking_error_v"] + 0.003


@pytest.mark.parametrize(("flags", "reason"), [
    (("--stall-after-s", "1.5"), "stale data"),
    (("--die-after-s", "1.5"), "link lost: serial: "),
    (("--drop-rate", "0.85", "--seed", "1"), "stale data"),
])
def test_loss_stall_or_death_drives_the_daemon_safe(tmp_path: Path, flags: tuple[str, ...],
                                                   reason: str) -> None:
    emu, port = start_emulator(*LEVITATING, *flags)  # lost while levitating
    try:
        code, d, out = run_daemon(serial_config(tmp_path, port), tmp_path, 4.0)
    finally:
        stop(emu)
    assert code == 4, out
    assert d["final_state"] == "safe" and d["faults"], d
    fault = d["faults"][0]
    # a dead peer is a lost link at the next read or write; a silent one is stale data
    assert fault.startswith(reason), fault
    m = re.search(r"no fresh sample for ([\d.]+) ms \(timeout ([\d.]+) ms\)", fault)
    if m:  # detected at the first cycle past the timeout: within one period plus that
        # cycle's wake lateness (bounded here by a second period, also on a loaded machine)
        assert float(m[1]) <= float(m[2]) + 2 * 5.0 + 1e-6
    assert any("ramp_down->safe" in e for e in d["events"])


def sigkill_daemon_until_the_trip(rig: subprocess.Popen[str], port: str, tmp_path: Path,
                                  who: str, extra: str = "") -> tuple[str, float, float]:
    """Run the daemon on ``rig`` (serving ``port``), SIGKILL it after 2 s and read the rig's
    stderr until it reports its watchdog trip: (that line, kill time, trip time; monotonic
    s). The rig is left running (the caller may still talk to it, then stops it). ``extra``:
    config text appended (e.g. a longer stale timeout for a rig whose ticks jitter)."""
    daemon = subprocess.Popen([*EXE, "run", "--config", str(serial_config(tmp_path, port, extra)),
                               "--duration", "30", "--quiet"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(2.0)
        assert daemon.poll() is None
        t_kill = time.monotonic()
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(timeout=10)
        assert rig.stderr is not None
        line = ""
        while "watchdog tripped" not in line:  # after "config: watchdog 50 ms"
            ready, _, _ = select.select([rig.stderr], [], [], 5.0)
            assert ready, f"{who} never reported a watchdog trip"
            line = rig.stderr.readline()
        return line, t_kill, time.monotonic()
    finally:
        if daemon.poll() is None:
            daemon.kill()


def watchdog_trip(line: str) -> tuple[float, float]:
    """(ms after the last valid command, coil voltage V) of a rig's watchdog-trip line."""
    m = re.search(r"watchdog tripped ([\d.]+) ms after the last valid command \(while armed\); "
                  r"coil driven to (-?[\d.]+) V", line)
    assert m, line
    return float(m[1]), float(m[2])


def test_sigkilled_daemon_leaves_the_coil_safe_within_the_watchdog(tmp_path: Path) -> None:
    # boots with 200 ms: the trip within 50 ms shows the daemon's CONFIG (rig_watchdog_s)
    emu, port = start_emulator("--watchdog-s", "0.2")
    try:
        line, t_kill, t_trip = sigkill_daemon_until_the_trip(emu, port, tmp_path, "the emulator")
    finally:
        stop(emu)
    after_ms, coil_v = watchdog_trip(line)
    # the watchdog, one sample period, and the Python emulator's own scheduling: its 5 ms
    # tick is a normal-priority process's (57.9 ms under two busy processes, in the loaded
    # strict suite); a rig's timer interrupt is not late, the C build's test keeps 1 ms
    assert after_ms <= 50.0 + 5.0 + 5.0
    assert coil_v == -3.0
    assert t_trip - t_kill < 1.0


def test_can_hil_on_the_virtual_bus(sim_reference: dict) -> None:
    from hal.emulator import EmulatorOptions, EmulatorThread

    # The emulator thread shares the GIL with the daemon: on the loaded shared machine a
    # 50 ms rig watchdog really trips (now a fault, `rig watchdog tripped`); this test is
    # about tracking over CAN, so the rig gets 0.2 s.
    with EmulatorThread(EmulatorOptions(watchdog_s=0.2, initial_y_v=0.0), transport="can",
                        can_interface="virtual", can_channel="hil-test"):
        cfg = with_overrides(Config(), {
            "hal.backend": "can", "hal.can.interface": "virtual", "hal.can.channel": "hil-test",
            "telemetry.enabled": False,
            "reference.profile": [{"t_s": 0.0, "r_v": 0.0}, {"t_s": 1.0, "r_v": 0.2}]})
        s = build_session(cfg, "real", 2.5)
        s.run()
    d = summarise(s)
    assert d["faults"] == [] and d["final_state"] == "safe"
    assert d["rms_tracking_error_v"] < 1.5 * sim_reference["rms_tracking_error_v"] + 0.002
    assert d["clock_source"] == "rig" and d["device"]["rig_watchdog_ms"] == 50  # CONFIG


def _socketcan_available() -> bool:
    try:
        socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    return Path("/sys/class/net/vcan0").exists()


@pytest.mark.skipif(not _socketcan_available(),
                    reason="hardware: SocketCAN is not available here (no AF_CAN / no vcan0); "
                           "run on a rig machine with `ip link add vcan0 type vcan`")
def test_can_hil_over_socketcan_across_processes(tmp_path: Path) -> None:
    emu = subprocess.Popen([*EXE, "emulate", "--can-interface", "socketcan", "--can-channel",
                            "vcan0"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        time.sleep(0.5)
        cfg = tmp_path / "can.toml"
        cfg.write_text('[hal]\nbackend = "can"\n[hal.can]\ninterface = "socketcan"\n'
                       'channel = "vcan0"\n[telemetry]\nenabled = false\n'
                       f'[control]\nsocket_path = "{tmp_path / "c.sock"}"\n' + PROFILE)
        code, d, out = run_daemon(cfg, tmp_path, 2.5)
    finally:
        stop(emu)
    assert code == 0 and d["faults"] == [], out
    assert np.isfinite(d["rms_tracking_error_v"])


def test_serial_hil_captures_a_sphere_resting_on_its_support_and_disarms_on_sighup(
        tmp_path: Path) -> None:
    """The emulated rig boots with the sphere on its support and the coil off (its default);
    the daemon lifts it, hands over to the MPC, and on SIGHUP lands it, ramps and disarms
    the rig."""
    emu, port = start_emulator()
    stats = tmp_path / "stats.json"
    cfg = serial_config(tmp_path, port, "[safety]\ncapture_rate_v_per_s = 1.0\n")
    daemon = subprocess.Popen([*EXE, "run", "--config", str(cfg), "--duration", "60",
                               "--quiet", "--stats-json", str(stats)], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        from tests.test_signals import wait_state

        sock = tmp_path / "ctl.sock"
        t_end = time.monotonic() + 20
        while not sock.exists():
            assert time.monotonic() < t_end and daemon.poll() is None
            time.sleep(0.05)
        wait_state(sock, "running")
        daemon.send_signal(signal.SIGHUP)
        out, _ = daemon.communicate(timeout=60)
        time.sleep(0.5)  # the rig's watchdog runs out after the daemon is gone
    finally:
        if daemon.poll() is None:
            daemon.kill()
        err = stop(emu)
    assert daemon.returncode == 0, out + err
    assert "disarmed); coil driven" in err, err  # the daemon disarmed the rig before leaving
    d = json.loads(stats.read_text())
    ev = d["events"]
    assert any("starting->capturing: resting at y=2.50" in e for e in ev), ev
    assert any("capturing->running: captured" in e for e in ev)
    assert any("landing->ramp_down: landed" in e for e in ev)
    assert d["final_state"] == "safe" and d["stop_reason"] == "signal SIGHUP"
    assert "while armed" not in err, err
