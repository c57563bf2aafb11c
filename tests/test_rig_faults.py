"""The rig's own report and exclusive access, for real: the daemon and the rig emulator as
two processes over a pty. Each fault is injected through the emulator's command line (or
a signal to the daemon) and must end safe with its own reason."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from tests.test_hil import EXE, ROOT, run_daemon, serial_config, start_emulator, stop


def emulator_counts(err: str) -> tuple[int, int]:
    """(commands, command streams) from the emulator's exit line."""
    m = re.search(r"(\d+) commands \((\d+) command streams\)", err)
    assert m, err
    return int(m[1]), int(m[2])


#: Limits that other checks than the one under test get on this shared, loaded machine: a
#: daemon stalled for 50 ms by other jobs really trips the rig's watchdog, and that is not
#: the case a test is about (test_watchdog_tripped_by_a_daemon_stall... keeps the default).
LENIENT = {"stale_timeout_s": 0.1, "max_sample_age_s": 0.05}


def hil(tmp: Path, duration_s: float, *flags: str, keep: tuple[str, ...] = (),
        **safety: float) -> tuple[int, dict, str]:
    """The emulator with ``flags`` (watchdog 0.2 s unless given) and a daemon whose
    ``[safety]`` is LENIENT (but for the keys in ``keep``) updated with ``safety``."""
    if "--watchdog-s" not in flags:
        flags = (*flags, "--watchdog-s", "0.2")
    if "--initial-y-v" not in flags:  # these faults come while levitating (the rig boots
        flags = (*flags, "--initial-y-v", "0")  # with the sphere on its support)
    limits = {k: v for k, v in LENIENT.items() if k not in keep} | safety
    extra = "[safety]\n" + "".join(f"{k} = {v}\n" for k, v in limits.items())
    emu, port = start_emulator(*flags)
    try:
        code, d, out = run_daemon(serial_config(tmp, port, extra), tmp, duration_s)
    finally:
        err = stop(emu)
    return code, d, out + err


def first_fault_s(d: dict) -> float:
    line = next(e for e in d["events"] if "fault:" in e)
    return float(line.split("s ", 1)[0])


def test_stuck_sensor_over_the_pty_faults_with_its_reason(tmp_path: Path) -> None:
    """The done-when case over the emulator, with the paper's 0.01 V sensor noise (a live
    sensor; a noise-free one freezing where the loop holds is detected only when the coil
    next moves, see docs/faults.md)."""
    code, d, out = hil(tmp_path, 4.0, "--sensor-fault", "stuck", "--fault-after-s", "2",
                       "--noise-std-v", "0.01")
    assert code == 4, out
    assert d["faults"][0].startswith("stuck sensor: "), d["faults"]
    assert d["final_state"] == "safe"


def test_ten_ms_of_delay_is_a_sample_age_fault(tmp_path: Path) -> None:
    """10 ms on every frame against a 9 ms limit: the estimated age is never below the true
    one (10.0-10.2 ms when used, measured against the emulator's clock), so it faults on
    the age once the rig's clock is mapped (0.2-0.45 s), long before the delayed loop loses
    the sphere (0.9 s at the earliest). Under the default 12 ms limit a 10 ms delay faults
    only through the estimate's upward error (1.2-5.2 ms, set by the STATUS phase): see
    docs/faults.md."""
    code, d, out = hil(tmp_path, 3.0, "--delay-s", "0.01", max_sample_age_s=0.009)
    assert code == 4, out
    assert d["faults"][0].startswith("sample age: "), d["faults"]
    assert first_fault_s(d) < 1.0  # at take-off, long before the sphere could fall


def test_delay_from_the_rig_sensor_is_a_sample_age_fault(tmp_path: Path) -> None:
    code, d, out = hil(tmp_path, 4.0, "--sensor-fault", "delay", "--fault-after-s", "2",
                       "--fault-delay-s", "0.01", keep=("max_sample_age_s",))
    assert code == 4, out
    assert d["faults"][0].startswith("sample age: "), d["faults"]


def test_an_undelayed_link_reports_a_sample_age_below_the_budget(tmp_path: Path) -> None:
    code, d, out = hil(tmp_path, 2.0, keep=("max_sample_age_s",))
    assert code == 0, out
    assert d["sample_age_max_ms"] > 0.0  # the rig's clock was mapped (STATUS seen)


def test_rig_disarmed_locally_faults_with_its_reason(tmp_path: Path) -> None:
    code, d, out = hil(tmp_path, 4.0, "--disarm-after-s", "2")
    assert code == 4, out
    assert d["faults"][0].startswith("rig not armed: "), d["faults"]


def test_rig_applying_another_input_faults_with_its_reason(tmp_path: Path) -> None:
    code, d, out = hil(tmp_path, 4.0, "--sensor-fault", "write_error", "--fault-after-s", "2")
    assert code == 4, out
    assert d["faults"][0].startswith("rig applies another input: "), d["faults"]


def test_rig_not_answering_exits_3_after_start_timeout(tmp_path: Path) -> None:
    code, d, out = hil(tmp_path, 4.0, "--stall-after-s", "0", start_timeout_s=0.5)
    assert code == 3, out
    assert d["faults"][0].startswith("rig not answering: no valid sample within 0.5 s"), d
    assert 0.5 <= first_fault_s(d) < 0.6


def test_watchdog_tripped_by_a_daemon_stall_faults_with_its_reason(tmp_path: Path) -> None:
    emu, port = start_emulator("--watchdog-s", "0.05")
    stats = tmp_path / "stats.json"
    try:
        daemon = subprocess.Popen([*EXE, "run", "--config", str(serial_config(tmp_path, port)),
                                   "--duration", "4", "--quiet", "--stats-json", str(stats)],
                                  cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True)
        time.sleep(2.0)
        daemon.send_signal(signal.SIGSTOP)  # a stall of the whole daemon: no commands
        time.sleep(0.2)
        daemon.send_signal(signal.SIGCONT)
        out, _ = daemon.communicate(timeout=30)
    finally:
        err = stop(emu)
    assert daemon.returncode == 4, out + err
    assert "watchdog tripped" in err
    faults = re.findall(r"faults: (.*)", out)
    assert faults and faults[0].startswith("rig watchdog tripped: "), out


def test_second_daemon_on_the_same_port_exits_3(tmp_path: Path) -> None:
    """A second `maglev-rt run` on the emulator's pty exits 3 before it sends anything;
    the emulator sees the commands of one daemon only (one sequence stream). The first runs
    until the second has exited, then is stopped by SIGTERM (a normal stop): with a fixed
    duration, a second daemon slow to start on a loaded machine found the port free."""
    emu, port = start_emulator("--watchdog-s", "0.2")
    first_dir, second_dir = tmp_path / "a", tmp_path / "b"
    first_dir.mkdir()
    second_dir.mkdir()
    lenient = "[safety]\n" + "".join(f"{k} = {v}\n" for k, v in LENIENT.items())
    first: subprocess.Popen[str] | None = None
    try:
        first = subprocess.Popen([*EXE, "run", "--config",
                                  str(serial_config(first_dir, port, lenient)),
                                  "--duration", "120", "--quiet", "--stats-json",
                                  str(first_dir / "stats.json")], cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert first.stdout is not None
        line = first.stdout.readline()
        while line and "running" not in line:  # the start-up lines, then the first state change
            line = first.stdout.readline()
        assert "running" in line, line
        second = subprocess.run([*EXE, "run", "--config", str(serial_config(second_dir, port)),
                                 "--duration", "1", "--quiet"], cwd=ROOT, capture_output=True,
                                text=True, timeout=60)
        assert first.poll() is None, "the first daemon ended before the second was refused"
        first.send_signal(signal.SIGTERM)
        rest, _ = first.communicate(timeout=30)
    finally:
        if first is not None and first.poll() is None:
            first.kill()
        err = stop(emu)
    assert second.returncode == 3, second.stdout + second.stderr
    assert "in use by another process" in second.stderr, second.stderr
    assert first.returncode == 0, rest
    sent = json.loads((first_dir / "stats.json").read_text())["device"]["commands_sent"]
    commands, streams = emulator_counts(err)
    assert streams == 1, err
    assert commands == sent + 1  # every command of the first daemon and its closing disarm


def test_a_command_read_by_the_rig_before_its_write_returns_never_makes_the_age_small() -> None:
    """The host is preempted inside the write, 3 ms after the bytes left: the rig reads
    the command meanwhile and writes its STATUS 0.5 ms later. The send time is the clock
    before the write, so the offset stays a lower bound and the age an upper bound (the
    clock after it made the age 1.5 ms too small)."""
    from hal.base import Sample
    from hal.protocol import FLAG_ARMED, SampleMsg, StatusMsg
    from hal.rig_link import MIN_BOUNDS
    from tests.test_rig_truth import MS, Clock, FakeLink

    class PreemptedInWrite(FakeLink):
        def _send(self, u_v: float, flags: int, sample_seq: int) -> None:
            self._cmd_seq += 1
            clock.t_ns += 3 * MS

    clock = Clock()
    link = PreemptedInWrite(clock)
    link.open()
    s = Sample()
    host_minus_rig_ns = 600 * MS
    up_delay_ns = 10 * MS
    for k in range(1, MIN_BOUNDS + 2):
        clock.t_ns = 1000 * MS * k
        sent_ns = clock.t_ns
        link.write(0.0)  # on the rig at sent_ns + 0.1 ms
        status_rig_ns = sent_ns + MS // 2 - host_minus_rig_ns  # 0.5 ms after the command
        sampled_rig_ns = status_rig_ns
        clock.t_ns = sampled_rig_ns + host_minus_rig_ns + up_delay_ns
        link.inbox += [SampleMsg(k, sampled_rig_ns // 1000, 0.1, 0.0, FLAG_ARMED),
                       StatusMsg(k, status_rig_ns // MS, 1, 0, FLAG_ARMED, 50, 0, k, 0, k)]
        link.read(s)
    assert link.rig_clock_offset_ns is not None
    assert link.rig_clock_offset_ns <= host_minus_rig_ns
    assert clock.t_ns - s.t_ns >= up_delay_ns


def test_rig_rebooting_mid_run_faults_as_a_restart(tmp_path: Path) -> None:
    """The rig reboots 1.5 s into the run (10 ms silent, then its sequence and clock from 0):
    named as a restart at its first sample, not as a 1.5 s old sample."""
    code, d, out = hil(tmp_path, 3.0, "--reboot-at-s", "1.5", keep=("max_sample_age_s",))
    assert code == 4, out
    assert d["faults"][0].startswith("rig restarted: its sample sequence went from "), d["faults"]
    assert d["final_state"] == "safe"


@pytest.mark.parametrize("step_s", ["-3", "0.5"])
def test_rig_clock_stepping_mid_run_faults_as_a_clock_step(tmp_path: Path, step_s: str) -> None:
    code, d, out = hil(tmp_path, 3.0, "--clock-step-at-s", "1.5", "--clock-step-s", step_s,
                       keep=("max_sample_age_s",))
    assert code == 4, out
    assert d["faults"][0].startswith("rig clock stepped: it advanced "), d["faults"]
    assert d["final_state"] == "safe"


def test_killed_emulator_is_a_lost_link_and_the_rig_watchdog_holds_the_coil() -> None:
    """SIGKILL to the emulator 1 s into the run closes the pty: the next read or write names
    the lost link, within a period or two of the kill (on the loop's clock), and the daemon
    says it is the rig's watchdog (50 ms, configured by the daemon), not its own write, that
    makes the coil safe."""
    from maglev_rt.config import Config, with_overrides
    from maglev_rt.runtime.session import build_session, summarise

    emu, port = start_emulator("--watchdog-s", "0.2")
    killed_ns = []

    def kill() -> None:
        emu.kill()
        killed_ns.append(time.monotonic_ns())

    try:
        cfg = with_overrides(Config(), {"hal.backend": "serial", "hal.serial.port": port,
                                        "telemetry.enabled": False,
                                        **{f"safety.{k}": v for k, v in LENIENT.items()}})
        s = build_session(cfg, "real", 30.0)
        timer = threading.Timer(1.0, kill)
        timer.start()
        s.run()
    finally:
        timer.cancel()
        stop(emu)
    d = summarise(s)
    assert d["faults"][0].startswith((f"link lost: serial: read from '{port}' failed: ",
                                      f"link lost: serial: write to '{port}' failed: ")), d
    sup = s.supervisor
    fault = next(e for e in sup.events if e.kind == "fault")
    latency_s = (sup._t0_ns + round(fault.t_s * 1e9) - killed_ns[0]) * 1e-9
    assert latency_s < 0.05, latency_s  # measured 3.5-4.3 ms: the first read after the hang-up
    safe = next(e for e in sup.events if e.state_to == "safe")
    assert safe.reason == ("coil: the link is lost, the rig's watchdog, not the daemon, drives"
                           " it to the safe value 50 ms after the last command the rig"
                           " received"), safe
    assert d["final_state"] == "safe" and s.exit_code == 4


def test_silent_can_rig_is_stale_data_and_only_its_watchdog_can_hold_the_coil() -> None:
    """CAN frames stop (the emulator stalls: what a pulled CAN cable shows on a bus that
    raises nothing): stale data, and the safe state does not claim the coil is safe by the
    daemon's write."""
    from hal.emulator import EmulatorOptions, EmulatorThread
    from maglev_rt.config import Config, with_overrides
    from maglev_rt.runtime.session import build_session, summarise

    with EmulatorThread(EmulatorOptions(watchdog_s=0.2, stall_after_s=1.0), transport="can",
                        can_interface="virtual", can_channel="silent-can"):
        cfg = with_overrides(Config(), {
            "hal.backend": "can", "hal.can.interface": "virtual",
            "hal.can.channel": "silent-can", "telemetry.enabled": False,
            "safety.stale_timeout_s": 0.1})
        s = build_session(cfg, "real", 3.0)
        s.run()
    d = summarise(s)
    assert d["faults"][0].startswith("stale data: "), d["faults"]
    safe = next(e for e in d["events"] if "ramp_down->safe" in e)
    assert "written, but the rig has sent nothing for" in safe, safe
    assert safe.endswith("if the link is lost, the rig's own watchdog, not the daemon, drives"
                         " it to the safe value"), safe
