"""CAN hardware in the loop between processes without SocketCAN: ``maglev-rt emulate`` and
``maglev-rt run`` on python-can's ``udp_multicast`` bus (``can://udp_multicast/GROUP:PORT``).

Each test has its own group and UDP port: on Linux a bus hears every group joined on its
port (``hal.can`` module docstring), so a port per test keeps parallel runs apart. The
traffic is decoded independently by a listener on the group (python-can) with cantools and
``docs/maglev.dbc``.
"""

from __future__ import annotations

import json
import os
import random
import re
import select
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hal.can import CanCodec, open_bus
from tests.test_hil import EXE, PROFILE, ROOT, sim_reference, stop, watchdog_trip

__all__ = ["sim_reference"]  # the fixture, imported: the same yardstick as tests/test_hil.py

pytest.importorskip("msgpack", reason="python-can's udp_multicast needs msgpack "
                    "(pip install 'python-can[multicast]'; a dependency of maglev-rt)")
DBC = ROOT / "docs" / "maglev.dbc"
NODE = CanCodec(1)


def fresh_channel() -> str:
    """A multicast group and a free UDP port of this machine, as ``GROUP:PORT``."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        port = s.getsockname()[1]
    return f"239.74.163.{random.randrange(2, 255)}:{port}"


def _multicast_problem() -> str | None:
    """Why IPv4 multicast does not loop back here (``None``: it does)."""
    ch = fresh_channel()
    try:
        a, b = open_bus("udp_multicast", ch), open_bus("udp_multicast", ch)
    except Exception as e:
        return f"cannot join a multicast group: {e}"
    try:
        import can

        a.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))
        return None if b.recv(2.0) is not None else "a frame sent to the group never came back"
    finally:
        a.shutdown()
        b.shutdown()


_PROBLEM = _multicast_problem()
pytestmark = pytest.mark.skipif(
    _PROBLEM is not None,
    reason=f"hardware: no IPv4 multicast on this machine's loopback ({_PROBLEM}); "
           "python-can's udp_multicast needs a multicast route")


def start_rig(channel: str, *flags: str) -> tuple[subprocess.Popen[str], str]:
    """``maglev-rt emulate`` on the group: the process and the device URL it printed. The
    rig starts levitating (``--initial-y-v 0``), as the tracking and fault timings here
    assume (it boots on its support otherwise: a capture first)."""
    p = subprocess.Popen([*EXE, "emulate", "--can-interface", "udp_multicast",
                          "--can-channel", channel, "--initial-y-v", "0", *flags], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout is not None
    ready, _, _ = select.select([p.stdout], [], [], 20.0)
    assert ready, "the emulator printed no URL"
    url = p.stdout.readline().strip()
    assert url == f"can://udp_multicast/{channel}?node_id=1", url
    return p, url


#: As tests/test_firmware.py's tracking runs: a stale-sample timeout of 60 ms instead of 20 ms
#: keeps a busy 2-core machine (the emulator is a Python process competing with the daemon,
#: its telemetry writer and the listener) from ending a run early; a killed rig is still
#: stale data, 40 ms later. The default is tested in tests/test_hil.py.
TRACKING = "[safety]\nstale_timeout_s = 0.06\n"


def write_config(tmp: Path, name: str, extra: str = "") -> Path:
    cfg = tmp / f"{name}.toml"
    cfg.write_text(f'[control]\nsocket_path = "{tmp / name}.sock"\n'
                   "[telemetry]\nenabled = false\n" + PROFILE + TRACKING + extra)
    return cfg


def daemon(cfg: Path, url: str, host_dir: Path, *args: str) -> subprocess.Popen[str]:
    """``maglev-rt run`` on ``url``, its lock files in ``host_dir`` (a directory per
    simulated host: the node's lock file is per machine)."""
    host_dir.mkdir(exist_ok=True)
    return subprocess.Popen([*EXE, "run", "--config", str(cfg), "--device", url, "--quiet",
                             *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "XDG_RUNTIME_DIR": str(host_dir)})


def wait_running(p: subprocess.Popen[str], sock: Path, timeout_s: float = 30.0) -> None:
    from tests.test_signals import wait_state

    t_end = time.monotonic() + timeout_s
    while not sock.exists():
        assert p.poll() is None, p.communicate()[0]
        assert time.monotonic() < t_end, "the daemon never opened its control socket"
        time.sleep(0.05)
    wait_state(sock, "running")


class Listener:
    """A third party on the group: every frame on the bus, (id, data), in a thread."""

    def __init__(self, channel: str) -> None:
        self.bus = open_bus("udp_multicast", channel)
        self.frames: list[tuple[int, bytes, bool, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.1)
            if m is not None:
                self.frames.append((m.arbitration_id, bytes(m.data), m.is_extended_id, m.dlc))

    def close(self) -> list[tuple[int, bytes, bool, int]]:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()
        return self.frames


def test_tracking_over_udp_multicast_between_processes_decoded_by_cantools(
        tmp_path: Path, sim_reference: dict) -> None:
    """(a) the daemon flies the step against the emulator in another process; (e) a
    listener's copy of the traffic: every frame decodes with cantools and the DBC, and each
    armed HostCommand's CoilVoltage is the recording's u_v of its cycle within 0.25 mV."""
    cantools = pytest.importorskip("cantools", reason="cantools reads the DBC (a dev dependency)")
    from maglev_rt.services.recording import cycle_table, read_recording

    channel = fresh_channel()
    listener = Listener(channel)
    rig, url = start_rig(channel, "--watchdog-s", "0.2")
    rrd, stats = tmp_path / "run.rrd", tmp_path / "stats.json"
    cfg = write_config(tmp_path, "a").read_text().replace("enabled = false", "grpc = false")
    (tmp_path / "a.toml").write_text(cfg)
    try:
        p = daemon(tmp_path / "a.toml", url, tmp_path / "host-a", "--duration", "2.5",
                   "--record", str(rrd), "--stats-json", str(stats))
        out, _ = p.communicate(timeout=90)
        time.sleep(0.3)  # the last frames (the disarm) reach the listener
    finally:
        err = stop(rig)
        frames = listener.close()
    assert p.returncode == 0, out + err
    d = json.loads(stats.read_text())
    assert d["faults"] == [] and d["final_state"] == "safe", d
    rms, rms_sim = d["rms_tracking_error_v"], sim_reference["rms_tracking_error_v"]
    assert rms < 1.5 * rms_sim + 0.002, (rms, rms_sim)
    assert d["device"]["foreign_commands"] == 0

    db = cantools.database.load_file(str(DBC))
    by_name: dict[str, list[dict[str, Any]]] = {}
    for can_id, data, extended, dlc in frames:
        assert not extended and dlc == 8, (hex(can_id), data)
        assert NODE.decode(can_id, data) is not None, (hex(can_id), data.hex())  # CRC, fields
        msg = db.get_message_by_frame_id(can_id)
        by_name.setdefault(msg.name, []).append(msg.decode(data, decode_choices=False))
    assert set(by_name) == {"RigSample", "HostCommand", "HostConfig", "RigConfig",
                            "RigStatus", "RigTiming"}, set(by_name)
    assert by_name["HostConfig"][0]["WatchdogMs"] == 50 == by_name["RigConfig"][0]["WatchdogMs"]

    table = cycle_table(read_recording(rrd))
    u_by_cycle = dict(zip(table["cycle"].tolist(), table["u_v"].tolist(), strict=True))
    armed = [c for c in by_name["HostCommand"] if c["Arm"]]
    assert len(armed) == d["cycles"] == len(u_by_cycle), (len(armed), d["cycles"])
    # command k (Seq k, from 1) is written by cycle k - 1
    errs = np.array([c["CoilVoltage"] - u_by_cycle[c["Seq"] - 1] for c in armed])
    assert np.all(np.abs(errs) <= 0.25e-3), np.abs(errs).max()
    last = by_name["HostCommand"][-1]  # the disarm sent at close
    assert not last["Arm"] and last["CoilVoltage"] == -3.0


def test_sigkilled_daemon_trips_the_rig_watchdog_over_udp_multicast(tmp_path: Path) -> None:
    """(b) SIGKILL the daemon mid-flight: the emulated rig's watchdog trips within the 50 ms
    the daemon configured and drives the coil to -3 V."""
    rig, url = start_rig(fresh_channel(), "--watchdog-s", "0.2")
    try:
        p = daemon(write_config(tmp_path, "b"), url, tmp_path / "host-b", "--duration", "30")
        try:
            wait_running(p, tmp_path / "b.sock")
            time.sleep(0.5)
            t_kill = time.monotonic()
            p.send_signal(signal.SIGKILL)
            p.wait(timeout=10)
            assert rig.stderr is not None
            line = ""
            while "watchdog tripped" not in line:
                ready, _, _ = select.select([rig.stderr], [], [], 5.0)
                assert ready, "the emulator never reported a watchdog trip"
                line = rig.stderr.readline()
            t_trip = time.monotonic()
        finally:
            if p.poll() is None:
                p.kill()
    finally:
        err = stop(rig)
    after_ms, coil_v = watchdog_trip(line)
    # the watchdog, one sample period, and the Python emulator's own scheduling: its 5 ms
    # tick is a normal-priority process's (57.9 ms under two busy processes, in the loaded
    # strict suite); a rig's timer interrupt is not late, the C build's test keeps 1 ms
    assert after_ms <= 50.0 + 5.0 + 5.0
    assert coil_v == -3.0
    assert t_trip - t_kill < 1.0
    assert "1 command streams" in err, err


def test_sigkilled_rig_leaves_the_daemon_safe_over_udp_multicast(tmp_path: Path) -> None:
    """(c) SIGKILL the emulator mid-flight: a UDP bus never fails, so the daemon sees stale
    data, lands in the safe state naming it, and exits 4."""
    rig, url = start_rig(fresh_channel())
    stats = tmp_path / "stats.json"
    try:
        p = daemon(write_config(tmp_path, "c"), url, tmp_path / "host-c", "--duration", "30",
                   "--stats-json", str(stats))
        wait_running(p, tmp_path / "c.sock")
        time.sleep(0.5)
        rig.send_signal(signal.SIGKILL)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        stop(rig)
    assert p.returncode == 4, out
    d = json.loads(stats.read_text())
    assert d["final_state"] == "safe" and d["faults"], d
    assert re.match(r"(stale data|link lost)", d["faults"][0]), d["faults"]
    assert any("ramp_down->safe" in e for e in d["events"])


def test_a_second_host_commanding_the_node_is_refused_or_detected(tmp_path: Path) -> None:
    """(d) While daemon A flies node 1: a second daemon on this host is refused by the
    node's lock file, one on another host (another lock directory) by its listen window,
    both exit 3 before sending; a host that does not listen (``listen_s = 0``) and commands
    the node anyway is detected (``another host is commanding node 1``): it faults at its
    first read, on A's commands, and A on the commands of its ramp to the safe value; both
    end in the safe state with exit 4."""
    rig, url = start_rig(fresh_channel(), "--watchdog-s", "0.2")
    stats_a = tmp_path / "a.json"
    a = daemon(write_config(tmp_path, "a"), url, tmp_path / "host-a", "--duration", "30",
               "--stats-json", str(stats_a))
    try:
        wait_running(a, tmp_path / "a.sock")
        same = daemon(write_config(tmp_path, "same"), url, tmp_path / "host-a",
                      "--duration", "5")
        out_same, _ = same.communicate(timeout=60)
        other = daemon(write_config(tmp_path, "other", "[hal.can]\nlisten_s = 0.2\n"), url,
                       tmp_path / "host-b", "--duration", "5")
        out_other, _ = other.communicate(timeout=60)
        assert a.poll() is None, a.communicate()[0]
        deaf = daemon(write_config(tmp_path, "deaf", "[hal.can]\nlisten_s = 0.0\n"), url,
                      tmp_path / "host-c", "--duration", "5")
        out_deaf, _ = deaf.communicate(timeout=60)
        out_a, _ = a.communicate(timeout=60)
    finally:
        for p in (a,):
            if p.poll() is None:
                p.kill()
        err = stop(rig)
    assert same.returncode == 3 and "in use by another process" in out_same, out_same
    assert other.returncode == 3, out_other
    assert "another host is commanding node 1" in out_other and "refusing" in out_other
    assert a.returncode == 4, out_a
    d = json.loads(stats_a.read_text())
    assert d["final_state"] == "safe", d
    assert d["faults"][0].startswith("another host is commanding node 1"), d["faults"]
    assert d["device"]["foreign_commands"] > 0
    assert deaf.returncode == 4 and "another host is commanding node 1" in out_deaf, out_deaf
    assert "command streams" in err
