"""hal.emulator: firmware rules on a virtual clock, fault knobs in a thread, and the
emulator as a real subprocess over a pty."""

from __future__ import annotations

import contextlib
import itertools
import random
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hal import protocol as proto
from hal.base import STATUS_OK, STATUS_STALE, HalReadError, Sample
from hal.emulator import (
    EXIT_DIED,
    AnswerPairing,
    EmulatorOptions,
    EmulatorThread,
    FaultyTx,
    RigFirmware,
    main,
)
from hal.serial import SerialRig
from maglev_rt.control.plant import PlantParams, equilibrium_u_v
from tests.conftest import default_device

REPO = Path(__file__).resolve().parents[1]
MS = 1_000_000


class Clock:
    def __init__(self) -> None:
        self.t_ns = 1_000 * MS

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, s: float) -> None:
        self.t_ns += round(s * 1e9)


def cmd(u_v: float, flags: int = proto.FLAG_CMD_ARM, seq: int = 1) -> proto.CommandMsg:
    return proto.CommandMsg(seq, u_v, flags)


# ----------------------------------------------------------------------------- firmware


def test_firmware_boots_as_the_document_says_sphere_on_its_support_coil_off() -> None:
    clk = Clock()
    fw = RigFirmware(EmulatorOptions(watchdog_s=0.1), clk)
    clk.advance(5.0)
    s = fw.tick(clk())
    assert (s.y_v, s.u_applied_v) == (2.5, proto.SAFE_U_V) and not fw.started
    assert not fw.check_watchdog(clk()), "no watchdog before the first command"
    assert s.t_us == 5_000_000


def test_firmware_holds_until_first_command() -> None:
    clk = Clock()
    fw = RigFirmware(EmulatorOptions(watchdog_s=0.1, initial_y_v=0.0), clk)  # levitating
    clk.advance(5.0)
    s = fw.tick(clk())
    assert s.y_v == 0.0 and s.flags == 0 and not fw.started
    assert s.u_applied_v == pytest.approx(equilibrium_u_v(PlantParams(), 0.0), abs=1e-3)
    assert not fw.check_watchdog(clk()), "no watchdog before the first command"
    assert s.t_us == 5_000_000


def test_firmware_starts_with_the_sphere_on_its_support() -> None:
    clk = Clock()
    fw = RigFirmware(EmulatorOptions(initial_y_v=2.5, floor_y_v=2.5, watchdog_s=10.0), clk)
    s = fw.tick(clk())
    assert s.y_v == 2.5 and s.u_applied_v == -3.0  # coil off, sphere resting
    fw.on_command(cmd(-3.0), clk())
    for _ in range(50):
        clk.advance(0.005)
        s = fw.tick(clk())
    assert s.y_v == 2.5 and fw.sim.on_floor  # stays on the support until lifted
    fw.on_command(cmd(5.0, seq=2), clk())
    for _ in range(40):
        clk.advance(0.005)
        s = fw.tick(clk())
    assert s.y_v < 2.4 and not fw.sim.on_floor


def test_firmware_applies_commands_and_watchdog_latches() -> None:
    clk = Clock()
    fw = RigFirmware(EmulatorOptions(watchdog_s=0.1, initial_y_v=0.0), clk)
    fw.on_command(cmd(1.0, proto.FLAG_CMD_ARM | proto.FLAG_CMD_CLEAR_WATCHDOG), clk())
    clk.advance(0.05)
    s = fw.tick(clk())
    assert fw.armed and s.flags == proto.FLAG_ARMED
    assert s.u_applied_v == pytest.approx(1.0)
    # Exactly the watchdog time: not yet; just past it: trips, once.
    clk.advance(0.05)
    assert not fw.check_watchdog(clk())
    clk.advance(0.001)
    assert fw.check_watchdog(clk())
    assert not fw.check_watchdog(clk())
    clk.advance(0.2)  # the driver slews 1 V -> -3 V at 50 V/s
    s = fw.tick(clk())
    assert s.flags == proto.FLAG_WATCHDOG and s.u_applied_v == pytest.approx(proto.SAFE_U_V)
    assert fw.watchdog_trips == 1
    # Latched: arming without clearing is ignored.
    fw.on_command(cmd(2.0), clk())
    clk.advance(0.1)
    s = fw.tick(clk())
    assert fw.tripped and s.u_applied_v == pytest.approx(proto.SAFE_U_V)
    fw.on_command(cmd(2.0, proto.FLAG_CMD_ARM | proto.FLAG_CMD_CLEAR_WATCHDOG), clk())
    clk.advance(0.1)
    s = fw.tick(clk())
    assert not fw.tripped and fw.armed and s.u_applied_v == pytest.approx(2.0)
    st = fw.status(clk(), frames_bad=4)
    assert (st.fw_major, st.watchdog_ms, st.watchdog_trips, st.frames_bad) == (2, 100, 1, 4)
    assert st.commands_ok == 3 and st.flags == proto.FLAG_ARMED


@pytest.mark.parametrize("mask", [0xFFFFFFFF, 0xFFFF])
def test_pairing_counts_each_kind_of_answer(mask: int) -> None:
    """The rules of docs/serial-protocol.md section 4a, as the C core's unit test has
    them, in the serial (32-bit) and CAN (16-bit, across its wrap) widths."""
    p = AnswerPairing()
    first = 65530 if mask == 0xFFFF else 1  # CAN: samples 65530.. wrap to 0 on the wire
    for seq in range(first, first + 4):
        p.sent(seq, seq * 5 * MS, seq * 5 * MS + 20_000)
    w = [seq & mask for seq in range(first, first + 4)]
    t = (first + 3) * 5 * MS + 300_000
    assert p.answer(w[3], t, mask) and p.s2c_ns == 280_000 and p.age_ns == 300_000
    assert not p.answer(w[3], t, mask) and p.duplicate == 1  # the same sample again
    assert not p.answer(w[1], t, mask) and p.reordered == 1  # older than the last answer
    assert not p.answer(0, t, mask)  # names no sample
    p.sent(first + 4, (first + 4) * 5 * MS, (first + 4) * 5 * MS + 20_000)
    p.sent(first + 5, (first + 5) * 5 * MS, (first + 5) * 5 * MS + 20_000)
    assert p.answer((first + 4) & mask, t + 10 * MS, mask) and p.stale == 1  # 5 was newer
    assert not p.answer((first + 400) & mask, t, mask) and p.stale == 2  # never sent
    assert p.answer((first + 5) & mask, t + 10 * MS, mask)  # the newest: not stale
    assert (p.paired, p.duplicate, p.stale, p.reordered) == (3, 1, 2, 1)


def test_firmware_disarm_command_drives_safe_value() -> None:
    clk = Clock()
    fw = RigFirmware(EmulatorOptions(watchdog_s=0.1), clk)
    fw.on_command(cmd(3.0), clk())
    clk.advance(0.05)
    fw.on_command(cmd(3.0, flags=0), clk())
    clk.advance(0.09)  # 6 V at 50 V/s takes 0.12 s from the last command
    fw.on_command(cmd(3.0, flags=0), clk())
    clk.advance(0.09)
    s = fw.tick(clk())
    assert not fw.armed and not fw.tripped and s.u_applied_v == pytest.approx(proto.SAFE_U_V)
    clk.advance(0.2)  # a disarmed rig still runs its watchdog
    assert fw.check_watchdog(clk())


def test_faulty_tx_drop_corrupt_delay() -> None:
    class FakeLink:
        description = "fake"
        frames_bad = 0

        def __init__(self) -> None:
            self.sent: list[Any] = []

        def corrupt(self, frame: bytes, rng: random.Random) -> bytes:
            return b"X" + frame

        def transmit(self, frame: bytes) -> None:
            self.sent.append(frame)

    link = FakeLink()
    tx = FaultyTx(link, EmulatorOptions(delay_s=0.01), random.Random(1))  # type: ignore[arg-type]
    tx.submit(b"a", 0)
    assert link.sent == [] and tx.flush(5 * MS) == 10 * MS
    assert tx.flush(10 * MS) is None and link.sent == [b"a"]
    link2 = FakeLink()
    tx2 = FaultyTx(link2, EmulatorOptions(drop_rate=0.5, corrupt_rate=0.5),  # type: ignore[arg-type]
                   random.Random(2))
    for _ in range(1000):
        tx2.submit(b"f", 0)
    assert 400 < tx2.dropped < 600 and 200 < tx2.corrupted < 300
    assert len(link2.sent) == 1000 - tx2.dropped
    assert sum(f == b"Xf" for f in link2.sent) == tx2.corrupted


def test_options_validation() -> None:
    assert EmulatorOptions().problems() == []
    bad = EmulatorOptions(period_s=0, corrupt_rate=1.5, delay_s=-1, die_after_s=-2)
    assert len(bad.problems()) == 4


# ----------------------------------------------------------------------------- in a thread


def collect(rig: SerialRig, duration_s: float, u_v: float | None = None) -> list[tuple[int, float]]:
    s = Sample()
    out = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        rig.read(s)
        if s.status == STATUS_OK:
            out.append((s.seq, s.y_v))
        if u_v is not None:
            rig.write(u_v)
    return out


def test_thread_corrupt_and_drop_are_counted_and_never_delivered() -> None:
    opts = EmulatorOptions(corrupt_rate=0.2, drop_rate=0.2, seed=3)
    with EmulatorThread(opts) as e:
        rig = default_device("serial", e.path, read_timeout_s=0.01)
        rig.open()
        try:
            got = collect(rig, 0.6, u_v=-3.0)
        finally:
            rig.close()
        tx = e.stats.tx
        assert tx is not None and tx.corrupted > 0 and tx.dropped > 0
    c = rig.counters()
    rejected = sum(v for k, v in c.items() if k.startswith("rejected_"))
    assert rejected > 0 and c["seq_lost"] > 0
    seqs = [q for q, _ in got]
    assert seqs == sorted(set(seqs)), "only fresh samples, in order"
    assert all(-10.0 <= y <= 10.0 for _, y in got)


def test_thread_stall_goes_stale_and_watchdog_trips() -> None:
    opts = EmulatorOptions(stall_after_s=0.3, watchdog_s=0.05)
    with EmulatorThread(opts) as e:
        rig = default_device("serial", e.path, read_timeout_s=0.01)
        rig.open()
        try:
            assert collect(rig, 0.2, u_v=1.0)
            time.sleep(0.3)
            rig.read(Sample())  # drain what was sent before the stall
            assert collect(rig, 0.2, u_v=1.0) == []
            assert e.firmware is not None and e.firmware.tripped
            assert e.alive
        finally:
            rig.close()


def test_thread_die_closes_the_pty() -> None:
    e = EmulatorThread(EmulatorOptions(die_after_s=0.2)).start()
    rig = default_device("serial", e.path)
    rig.open()
    try:
        with pytest.raises(HalReadError):
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                rig.read(Sample())
                time.sleep(0.005)
        assert e.stats.exit_code == EXIT_DIED
    finally:
        rig.close()
        e.stop()


def test_main_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["--corrupt-rate", "2"], ["--can-interface", "virtual"], ["--period-s", "0"]):
        with pytest.raises(SystemExit) as ei:
            main(argv)
        assert ei.value.code == 2
    assert "corrupt_rate" in capsys.readouterr().err


# ----------------------------------------------------------------------------- subprocess


@contextlib.contextmanager
def emulator_process(*args: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    p = subprocess.Popen(
        [sys.executable, "-m", "hal.emulator", *args], cwd=REPO, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        assert p.stdout is not None
        line = p.stdout.readline().strip()
        assert line, p.stderr.read() if p.stderr else ""
        yield p, line
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(5)


def test_process_streams_watchdog_and_sigterm() -> None:
    with emulator_process("--watchdog-s", "0.1", "--seed", "1", "--print", "pty") as (p, line):
        assert line.startswith("PTY /dev/")
        rig = default_device("serial", line.split()[1], read_timeout_s=0.01)
        rig.open()
        try:
            s = Sample()
            stamps = []
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                rig.read(s)
                if s.status == STATUS_OK:
                    stamps.append((s.seq, rig.rig_t_us))
                rig.write(1.0)
            assert 40 <= len(stamps) <= 150
            steps = [(t1 - t0) / (q1 - q0) for (q0, t0), (q1, t1) in itertools.pairwise(stamps)]
            assert 4000 <= statistics.median(steps) <= 6000, "~5 ms between samples"
            assert rig.u_applied_v == pytest.approx(1.0, abs=1e-3)
            assert not rig.watchdog_tripped
            # No more commands: the rig goes safe by itself within the watchdog time + slew.
            end = time.monotonic() + 0.6
            while time.monotonic() < end:
                rig.read(s)
                time.sleep(0.005)
            assert rig.watchdog_tripped and rig.u_applied_v == pytest.approx(proto.SAFE_U_V)
            assert rig.last_status is not None and rig.last_status.watchdog_trips == 1
        finally:
            rig.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(5) == 0
        assert p.stderr is not None and "watchdog trips" in p.stderr.read()


def test_process_corruption_counted_by_host_decoder() -> None:
    with emulator_process("--corrupt-rate", "0.3", "--drop-rate", "0.1") as (p, line):
        assert line.startswith("serial:///dev/"), "the default first line is a --device URL"
        rig = default_device("serial", line.removeprefix("serial://"), read_timeout_s=0.01)
        rig.open()
        try:
            got = collect(rig, 0.5)
        finally:
            rig.close()
        c = rig.counters()
        assert sum(v for k, v in c.items() if k.startswith("rejected_")) > 5
        assert c["seq_lost"] > 5
        assert got and all(-10.0 <= y <= 10.0 for _, y in got)
        p.terminate()
        assert p.wait(5) == 0


def test_process_die_after_host_sees_error_or_stale() -> None:
    with emulator_process("--die-after-s", "0.4") as (p, line):
        rig = default_device("serial", line.removeprefix("serial://"), read_timeout_s=0.01)
        rig.open()
        try:
            assert collect(rig, 0.2)
            assert p.wait(5) == EXIT_DIED
            s = Sample()
            outcome = "stale"
            try:
                for _ in range(50):
                    rig.read(s)
                    assert s.status == STATUS_STALE
            except HalReadError as exc:
                outcome = "error"
                assert line.removeprefix("serial://") in str(exc)
            # The contract allows stale or an error; on Linux a dead pty master is a hang-up.
            assert outcome == "error"
        finally:
            rig.close()


def test_process_stall_then_sigterm() -> None:
    with emulator_process("--stall-after-s", "0.2") as (p, line):
        rig = default_device("serial", line.removeprefix("serial://"), read_timeout_s=0.01)
        rig.open()
        try:
            time.sleep(0.35)
            rig.read(Sample())
            assert collect(rig, 0.2) == []
            assert p.poll() is None
        finally:
            rig.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(5) == 0


def test_process_help() -> None:
    out = subprocess.run([sys.executable, "-m", "hal.emulator", "--help"], cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0
    for flag in ("--corrupt-rate", "--drop-rate", "--delay-s", "--stall-after-s",
                 "--die-after-s", "--seed", "--watchdog-s", "--noise-std-v", "--k-scale",
                 "--can-interface", "--can-channel"):
        assert flag in out.stdout


# ----------------------------------------------------------------------------- sensor faults


def _fw_after_fault(kind: str, **kw: Any) -> tuple[RigFirmware, Clock, list[Any]]:
    """A firmware with ``kind`` injected 0.05 s after the first command, ticked 0.1 s."""
    clk = Clock()
    fw = RigFirmware(EmulatorOptions(watchdog_s=1.0, noise_std_v=0.01, sensor_fault=kind,
                                     fault_after_s=0.05, **kw), clk)
    fw.on_command(cmd(fw.initial_u_v), clk())
    out = []
    for _ in range(20):
        clk.advance(0.005)
        out.append(fw.tick(clk()))
    return fw, clk, out


def test_emulator_sensor_faults_on_the_wire() -> None:
    _, _, s = _fw_after_fault("stuck")
    assert len({m.y_v for m in s[11:]}) == 1 and len({m.y_v for m in s[:10]}) > 5
    _, _, s = _fw_after_fault("nan")
    assert all(m.flags & proto.FLAG_SENSOR_FAULT for m in s[11:])
    assert not any(m.flags & proto.FLAG_SENSOR_FAULT for m in s[:10])
    _, _, s = _fw_after_fault("stale")
    assert all(m is not None for m in s[:10]) and all(m is None for m in s[11:])
    _, clk, s = _fw_after_fault("delay", fault_delay_s=0.02)
    ages_us = [(clk() - 1_000 * MS) // 1000 - (19 - i) * 5000 - m.t_us
               for i, m in enumerate(s)]
    assert ages_us[:10] == [0] * 10 and all(19_000 <= a <= 21_000 for a in ages_us[12:])
    fw, clk, _ = _fw_after_fault("write_error")
    u_before = fw.u_applied_v
    fw.on_command(cmd(u_before + 1.0, seq=2), clk())
    clk.advance(0.1)
    assert fw.u_applied_v == pytest.approx(u_before) and fw.driver_errors == 1


def test_emulator_disarm_after_s_holds_the_coil_safe() -> None:
    clk = Clock()
    fw = RigFirmware(EmulatorOptions(watchdog_s=1.0, disarm_after_s=0.05), clk)
    fw.on_command(cmd(1.0), clk())
    clk.advance(0.06)
    m = fw.tick(clk())
    assert not m.flags & proto.FLAG_ARMED and fw.disabled
    fw.on_command(cmd(2.0, seq=2), clk())  # ignored while disabled
    clk.advance(0.2)
    assert fw.u_applied_v == pytest.approx(proto.SAFE_U_V)


def test_emulator_cli_rejects_an_unknown_sensor_fault() -> None:
    with pytest.raises(SystemExit) as e:
        main(["--sensor-fault", "gremlin"])
    assert e.value.code == 2
