"""The rig-synchronous loop (``loop.clock_source``, :class:`RigClock`), the CONFIG message
that sends ``rig_watchdog_s`` to the rig, and the sample-to-command latency at both ends."""

from __future__ import annotations

import binascii
import itertools
import os
import re
import struct
import subprocess
import sys
import time
import tty

import pytest

from hal.base import STATUS_OK, Sample
from hal.emulator import EmulatorOptions, EmulatorThread
from hal.protocol import ConfigMsg
from hal.rig_link import CONFIG_RETRIES, RigLink
from maglev_rt.config import Config, ConfigError, with_overrides
from maglev_rt.config.rules import resolved_clock_source
from maglev_rt.runtime.clock import RealClock, RigClock
from maglev_rt.runtime.session import build_session, summarise
from tests.conftest import default_device


class FakeRig:
    """A sample source whose samples (seq, arrival) arrive when the test says."""

    def __init__(self) -> None:
        self.arrivals: list[tuple[int, int] | None] = []
        self.sample_arrival_ns = 0
        self.sample_seq = -1
        self.waited_until: list[int] = []

    def wait_sample(self, deadline_ns: int) -> bool:
        self.waited_until.append(deadline_ns)
        a = self.arrivals.pop(0)
        if a is None:
            return False
        self.sample_seq, self.sample_arrival_ns = a
        return True


def test_rig_clock_locks_to_the_earliest_arrivals_and_keeps_the_nominal_one_when_missing(
) -> None:
    rig = FakeRig()
    clk = RigClock(rig, RealClock("sleep"), lead_s=0.0005, grace_s=0.002, period_s=0.005)
    t0 = clk.now_ns()
    ms = 1_000_000
    p = 5 * ms
    rig.arrivals = [(10, t0 + 123), None, (12, t0 + 2 * p + 123 + 2 * ms),
                    (13, t0 + 3 * p + 100), (14, t0 + 4 * p + 150)]
    clk.sleep_until(t0)
    assert clk.aligned(t0) == t0 + 123  # the first sample sets the phase
    assert rig.waited_until[-1] == t0 + 2 * ms  # due time + grace
    clk.sleep_until(t0 + 123 + p)
    assert clk.aligned(t0 + 123 + p) == t0 + 123 + p  # missing: the nominal deadline
    clk.sleep_until(t0 + 123 + 2 * p)  # 2 ms late: the due time stays (plus the leak)
    assert clk.aligned(t0 + 123 + 2 * p) == t0 + 123 + 2 * p + 1000
    clk.sleep_until(t0 + 3 * p)  # earlier than due: a new minimum
    assert clk.aligned(t0 + 3 * p) == t0 + 3 * p + 100
    clk.sleep_until(t0 + 4 * p)
    assert clk.aligned(t0 + 4 * p) == t0 + 4 * p + 100 + 1000
    rig.arrivals = [(15 + i, t0 + (5 + i) * p + 30 * ms) for i in range(3)]  # a restart
    for i in range(3):
        clk.sleep_until(t0 + (5 + i) * p)
        due = clk.aligned(t0 + (5 + i) * p)
    assert due == t0 + 7 * p + 30 * ms  # re-locked after three in a row
    assert (clk.synced, clk.missed, clk.relocks) == (7, 1, 2)
    with pytest.raises(ValueError):
        RigClock(rig, RealClock("sleep"), lead_s=-1.0, grace_s=0.0)


class TimedRig:
    """A sample source whose next sample arrives ``after_ns`` after the first
    :meth:`wait_sample` call (``None``: never); each call is recorded as (called at,
    until)."""

    def __init__(self, after_ns: int | None) -> None:
        self.after_ns = after_ns
        self.arrival_ns: int | None = None
        self.sample_arrival_ns = 0
        self.sample_seq = -1
        self.calls: list[tuple[int, int]] = []

    def wait_sample(self, deadline_ns: int) -> bool:
        now = time.monotonic_ns()
        self.calls.append((now, deadline_ns))
        if self.arrival_ns is None and self.after_ns is not None:
            self.arrival_ns = now + self.after_ns
        if self.arrival_ns is None or self.arrival_ns > deadline_ns:
            time.sleep(max(0, deadline_ns - now) * 1e-9)
            return False
        time.sleep(max(0, self.arrival_ns - now) * 1e-9)
        self.sample_seq, self.sample_arrival_ns = 0, self.arrival_ns
        return True


def test_rig_clock_waits_for_the_sample_in_the_base_clocks_slices() -> None:
    """With ``loop.sleep_slice_s`` the wait on the device is cut in slices too (no single
    wait longer than one slice), and still ends at the sample's arrival; without, it is
    one wait until the grace runs out."""
    ms = 1_000_000
    rig = TimedRig(ms // 2)  # 0.5 ms after the device wait starts: at least two slices
    clk = RigClock(rig, RealClock("sleep", sleep_slice_s=0.0001), lead_s=0.001,
                   grace_s=0.01, period_s=0.005)
    t0 = time.monotonic_ns() + 2 * ms
    clk.sleep_until(t0)
    assert clk.synced == 1 and clk.aligned(t0) == rig.arrival_ns
    assert len(rig.calls) >= 2 and all(until - at <= 100_000 for at, until in rig.calls)
    assert rig.calls[-1][1] <= t0 + 10 * ms  # never past the grace

    never = TimedRig(None)
    one = RigClock(never, RealClock("sleep", sleep_slice_s=0.0), lead_s=0.001, grace_s=0.002,
                   period_s=0.005)
    t1 = time.monotonic_ns() + 2 * ms
    one.sleep_until(t1)
    assert one.missed == 1 and [u for _, u in never.calls] == [t1 + 2 * ms]


def test_clock_source_resolution_and_rule() -> None:
    assert resolved_clock_source(Config()) == "host"
    assert resolved_clock_source(with_overrides(Config(), {"hal.backend": "serial"})) == "rig"
    assert resolved_clock_source(with_overrides(Config(), {"hal.backend": "can"})) == "rig"
    cfg = with_overrides(Config(), {"hal.backend": "serial", "loop.clock_source": "host"})
    assert resolved_clock_source(cfg) == "host"
    with pytest.raises(ConfigError, match=r"loop\.clock_source.*serial"):
        with_overrides(Config(), {"loop.clock_source": "rig"})  # the simulated rig has no clock
    with pytest.raises(ConfigError, match=r"loop\.rig_lead_s"):
        with_overrides(Config(), {"loop.rig_lead_s": 0.005})


def test_wait_sample_returns_on_arrival_and_read_publishes_it() -> None:
    with EmulatorThread(EmulatorOptions(status_period_s=0.02)) as emu:
        rig = default_device("serial", emu.path, read_timeout_s=0.0)
        rig.open()
        try:
            s = Sample()
            deadline = time.monotonic_ns() + 50_000_000
            assert rig.wait_sample(deadline)
            t_arrival = rig.sample_arrival_ns
            assert time.monotonic_ns() < deadline
            rig.read(s)
            assert s.status == STATUS_OK and s.t_ns == t_arrival  # t_ns is the arrival
            assert s.rx_ns == t_arrival
            # once STATUS messages bound the rig's clock offset, t_ns is the rig's sampling
            # time (earlier: an upper bound of the age); rx_ns stays the arrival, where the
            # loop's sample_to_command_us starts (it started at t_ns, a period too early)
            earlier = 0
            for _ in range(60):
                rig.write(2.6)
                assert rig.wait_sample(time.monotonic_ns() + 50_000_000)
                t_arrival = rig.sample_arrival_ns
                rig.read(s)
                assert s.rx_ns == t_arrival and s.t_ns <= s.rx_ns
                earlier += s.t_ns < s.rx_ns
            assert earlier > 20
        finally:
            rig.close()


def check_configured_and_enforced(rig: RigLink, emu: EmulatorThread) -> None:
    """Open ``rig`` (asking for 80 ms), wait for the acknowledgement, then stop commanding:
    the rig must trip within 80 ms (plus a sample period and scheduling)."""
    rig.open()
    try:
        s = Sample()
        end = time.monotonic() + 0.5
        while time.monotonic() < end and rig.rig_watchdog_ms != 80:
            rig.read(s)
            rig.write(0.0)
        assert emu.firmware is not None and emu.firmware.watchdog_ms == 80
        # a STATUS already on its way when the CONFIG went out may cause one resend
        assert rig.rig_watchdog_ms == 80 and 1 <= rig.counters()["config_sent"] <= 2
        t0 = time.monotonic()
        while not rig.watchdog_tripped and time.monotonic() - t0 < 1.0:
            rig.read(s)
        assert rig.watchdog_tripped and time.monotonic() - t0 < 0.3
    finally:
        rig.close()


def test_config_sets_the_emulator_watchdog_and_status_acknowledges_it() -> None:
    with EmulatorThread(EmulatorOptions(watchdog_s=0.5)) as emu:
        check_configured_and_enforced(
            default_device("serial", emu.path, read_timeout_s=0.01, rig_watchdog_s=0.08), emu)


def test_config_is_resent_while_the_rig_reports_another_watchdog_then_given_up() -> None:
    with EmulatorThread(EmulatorOptions(watchdog_s=0.5, status_period_s=0.02)) as emu:
        assert emu.firmware is not None
        emu.firmware.on_config = lambda cfg: None  # type: ignore[method-assign]  # old rig
        rig = default_device("serial", emu.path, read_timeout_s=0.01, rig_watchdog_s=0.05)
        rig.open()
        try:
            s = Sample()
            end = time.monotonic() + 0.6
            while time.monotonic() < end:
                rig.read(s)
                rig.write(0.0)
            c = rig.counters()
            assert c["rig_watchdog_ms"] == 500  # what the rig really enforces
            assert c["config_sent"] == 1 + CONFIG_RETRIES
        finally:
            rig.close()


def test_serial_session_runs_on_the_rig_clock_and_reports_both_latencies() -> None:
    with EmulatorThread(EmulatorOptions()) as emu:
        cfg = with_overrides(Config(), {
            "hal.backend": "serial", "hal.serial.port": emu.path, "telemetry.enabled": False,
            # the emulator thread shares the GIL with the loop: on a busy machine a 20 ms
            # gap in its samples is not what this test is about (tests/test_hil.py is)
            "safety.stale_timeout_s": 0.06,
            "reference.profile": [{"t_s": 0.0, "r_v": 0.0}, {"t_s": 0.5, "r_v": 0.1}]})
        s = build_session(cfg, "real", 1.0)
        assert isinstance(s.clock, RigClock) and s.device.read_timeout_s == 0.0
        s.run()
    d = summarise(s)
    assert d["faults"] == [] and d["clock_source"] == "rig"
    assert d["rig_clock"]["synced_cycles"] > 100
    s2c = d["sample_to_command_us"]
    assert 0 < s2c["p50"] <= s2c["p99"] <= s2c["max"]
    rig_side = emu.stats.quantiles_us(emu.stats.latency_ns)
    assert rig_side["count"] > 100 and rig_side["p50"] <= rig_side["p99"] <= rig_side["max"]
    # Every command named its sample: the rig paired nearly all of them, and its figure
    # for the same pairs is the daemon's plus the transfer both ways (here a pty between
    # two threads of one process: GIL hand-overs included, so within a period), never
    # less than the daemon's by more than the write itself.
    pairing = emu.firmware.pairing if emu.firmware is not None else None
    assert pairing is not None and pairing.paired >= 0.9 * d["device"]["commands_sent"]
    assert pairing.reordered == 0
    assert s2c["p50"] - 100.0 <= rig_side["p50"] <= s2c["p50"] + 5000.0
    dev = d["device"]
    assert dev["rig_s2c_us"] > 0 and dev["rig_answers_reordered"] == 0
    # the host's commands that named an already named sample are the rig's duplicates
    # (the disarm at close names none; the newest STATUS may predate the last ones)
    assert dev["rig_answers_duplicate"] <= pairing.duplicate == dev["answers_repeated"]


def test_can_config_round_trip_and_field_checks() -> None:
    from hal.can import CanCodec

    codec = CanCodec(3)
    assert (codec.config_id, codec.config_ack_id) == (0x692, 0x693)
    m = codec.decode(codec.config_id, codec.encode_config(7, 50))
    assert m == ConfigMsg(7, 50, 0)
    assert codec.decode(codec.config_ack_id, codec.encode_config(7, 50, ack=True)) == m
    bad = bytearray(codec.encode_config(7, 50))
    bad[3] = 1  # a reserved byte
    bad[7] = codec.crc(codec.config_id, bad)
    assert codec.decode(codec.config_id, bytes(bad)) is None
    assert codec.rejected["bad_field"] == 1
    with pytest.raises(ValueError):
        codec.encode_config(1, 0)


def test_can_config_sets_the_emulator_watchdog_and_the_rig_answers() -> None:

    with EmulatorThread(EmulatorOptions(watchdog_s=0.5), transport="can",
                        can_interface="virtual", can_channel="cfg-test") as emu:
        check_configured_and_enforced(
            default_device("can", "virtual", "cfg-test", None, read_timeout_s=0.01, rig_watchdog_s=0.08), emu)


# ----------------------------------------------------------------------------- the rig's time


def cobs_frames(stream: bytes) -> list[bytes]:
    """The payloads of ``stream`` (docs/serial-protocol.md, section 2), decoded here, not by
    hal.protocol: COBS pieces split at 0x00, version 2, CRC-16/CCITT-FALSE checked."""
    out = []
    for piece in stream.split(b"\x00")[1:-1]:  # the first may be a partial frame
        raw, i = bytearray(), 0
        while i < len(piece):
            code = piece[i]
            raw += piece[i + 1:i + code]
            i += code
            if code != 0xFF and i < len(piece):
                raw.append(0)
        if len(raw) > 3 and raw[0] == 2 and binascii.crc_hqx(bytes(raw[:-2]), 0xFFFF) == \
                struct.unpack_from("<H", raw, len(raw) - 2)[0]:
            out.append(bytes(raw))
    return out


def test_emulator_keeps_the_rigs_clock_with_two_busy_processes() -> None:
    """SAMPLE every 5.000 ms and STATUS every 100 ms of the rig's time over 10 s, with two
    busy processes competing for the two cores: every SAMPLE's t_us is its seq times the
    period from one epoch (a late tick keeps its schedule; the periods it passed advance
    seq and are the emulator's overruns), read from the bytes by a decoder of its own."""
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        emu = subprocess.Popen([sys.executable, "-m", "hal.emulator", "--duration-s", "10.5"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert emu.stdout is not None
        path = emu.stdout.readline().strip().removeprefix("serial://")
        fd = os.open(path, os.O_RDONLY | os.O_NOCTTY)
        tty.setraw(fd)
        stream = bytearray()
        try:
            while True:
                try:
                    data = os.read(fd, 4096)
                except OSError:  # EIO: the emulator exited and closed its side
                    break
                if not data:
                    break
                stream += data
        finally:
            os.close(fd)
        _, err = emu.communicate(timeout=20)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    frames = cobs_frames(bytes(stream))
    samples = [struct.unpack_from("<II", f, 2) for f in frames if f[1] == 1 and len(f) == 17]
    status = [struct.unpack_from("<II", f, 2) for f in frames if f[1] == 3 and len(f) == 41]
    assert len(samples) > 1800 and len(status) > 90, (len(samples), len(status), err)
    seqs = [s for s, _ in samples]
    assert all(b > a for a, b in itertools.pairwise(seqs)), "seq only grows"
    # the rig clock: t_us = epoch + 5000 * seq for every sample, late or not
    epoch = samples[0][1] - 5000 * samples[0][0]
    assert all(t - 5000 * s == epoch for s, t in samples), "a sample off the rig's grid"
    (s0, t0), (s1, t1) = samples[0], samples[-1]
    assert (t1 - t0) / (s1 - s0) == pytest.approx(5000.0, rel=1e-3)
    assert t1 - t0 >= 9_500_000  # 10 s of the rig's time
    # the periods that were never sampled are the overruns the emulator counts
    m = re.search(r"(\d+) overruns", err)
    assert m, err
    assert (s1 - s0 + 1) - len(samples) <= int(m[1])
    (q0, u0), (q1, u1) = status[0], status[-1]
    assert [q for q, _ in status] == list(range(q0, q1 + 1))
    assert (u1 - u0) / (q1 - q0) == pytest.approx(100.0, rel=1e-2)
