"""The rig's clock on the host's (hal.rig_link) and the checks of the rig's own report
(maglev_rt.runtime.rig_truth), driven message by message with a hand-made clock."""

from __future__ import annotations

import math

import pytest

from hal.base import RIG_ARMED, RIG_SENSOR_FAULT, RIG_WATCHDOG, STATUS_OK, HalRigFaultError, Sample
from hal.protocol import FLAG_ARMED, FLAG_SENSOR_FAULT, FLAG_WATCHDOG, SampleMsg, StatusMsg
from hal.rig_link import RigLink
from maglev_rt.config.schema import SafetyConfig
from maglev_rt.runtime.rig_truth import RigMonitor

MS = 1_000_000


class Clock:
    def __init__(self) -> None:
        self.t_ns = 1000 * MS

    def __call__(self) -> int:
        return self.t_ns


class FakeLink(RigLink):
    """A RigLink whose transport is a list of messages the test delivers."""

    def __init__(self, clock: Clock) -> None:
        super().__init__(32, clock)
        self.inbox: list[object] = []

    def open(self) -> None:
        self._link_opened()

    def close(self) -> None: ...

    def _receive(self) -> None:
        for m in self.inbox:
            self._take(m)  # type: ignore[arg-type]
        self.inbox.clear()

    def _wait_rx(self, timeout_s: float) -> None:
        self._receive()

    def _send(self, u_v: float, flags: int, sample_seq: int) -> None:
        self._cmd_seq += 1


def test_flag_bits_are_the_protocols() -> None:
    assert (RIG_ARMED, RIG_WATCHDOG, RIG_SENSOR_FAULT) == (FLAG_ARMED, FLAG_WATCHDOG,
                                                          FLAG_SENSOR_FAULT)


@pytest.mark.parametrize("up_delay_ms", [0, 10])
def test_rig_time_maps_to_host_time_and_shows_a_delay(up_delay_ms: int) -> None:
    """The rig's clock is 600 ms behind the host's. Commands reach the rig in 1 ms; its
    samples and statuses reach the host ``up_delay_ms`` later. The mapped sampling time
    makes the age at least the delay and at most delay + one period + 2 ms."""
    clock = Clock()
    link = FakeLink(clock)
    link.open()
    s = Sample()
    rig_minus_host_ns = -600 * MS
    ages = []
    for k in range(1, 100):  # one 5 ms period per step
        clock.t_ns += 5 * MS
        link.write(0.0)  # command k sent now, received by the rig 1 ms later
        rig_rx_ns = clock.t_ns + 1 * MS + rig_minus_host_ns
        sampled_rig_ns = rig_rx_ns + 3 * MS  # the rig samples 3 ms after the command
        clock.t_ns += 4 * MS + up_delay_ms * MS  # ... and it arrives this much later
        link.inbox.append(SampleMsg(k, sampled_rig_ns // 1000, 0.1, 0.0, FLAG_ARMED))
        if k % 10 == 0:  # a STATUS written at the sample
            link.inbox.append(StatusMsg(k // 10, sampled_rig_ns // MS, 1, 0, FLAG_ARMED, 50, 0,
                                        k, 0, k))
        link.read(s)
        assert s.status == STATUS_OK and s.rig_flags == FLAG_ARMED
        if link.rig_clock_offset_ns is not None:
            ages.append(clock.t_ns - s.t_ns)
        clock.t_ns -= 4 * MS + up_delay_ms * MS  # back onto the 5 ms grid
    assert ages, "no STATUS bounded the offset"
    d = up_delay_ms * MS
    assert all(d <= a <= d + 5 * MS + 2 * MS for a in ages), [a / MS for a in ages]


def test_without_a_status_the_sample_time_is_the_receive_time() -> None:
    clock = Clock()
    link = FakeLink(clock)
    link.open()
    s = Sample()
    link.inbox.append(SampleMsg(1, 123, 0.1, 0.5, FLAG_ARMED))
    link.read(s)
    assert s.t_ns == clock.t_ns and s.u_applied_v == 0.5


def steady(n: int, seq0: int = 1, t0_us: int = 7_000_000) -> list[tuple[int, int, int]]:
    """``n`` samples of a healthy rig: (seq, t_us, host ms since the previous)."""
    return [(seq0 + k, (t0_us + 5000 * k) & 0xFFFFFFFF, 5) for k in range(n)]


@pytest.mark.parametrize(("tail", "reason"), [
    ([(1, 2000, 15), (2, 7000, 5)], "rig restarted: its sample sequence went from 10 to 1"),
    ([(11, 7_050_000 - 3_000_000, 5)], "rig clock stepped: it advanced -2995.0 ms"),
    ([(11, 7_050_000 + 500_000, 5)], "rig clock stepped: it advanced +505.0 ms"),
    ([(11, 7_050_000, 200), *steady(3, 12, 7_055_000)], ""),  # the host stalled 200 ms
    ([(11 + k, 7_050_000 + 5000 * k, 0) for k in range(20)], ""),  # ... then a burst
    ([(60, 7_295_000, 250)], ""),  # 49 samples lost on the way
    ([(11, 7_050_000 - 20_000, 5)], ""),  # 20 ms old samples: the sample age judges them
], ids=["reboot", "step-back-3s", "step-forward-0.5s", "host-stall", "burst", "lost",
        "late-sample"])
def test_a_restart_or_clock_step_of_the_rig_is_a_fault_by_its_name(
        tail: list[tuple[int, int, int]], reason: str) -> None:
    """The rig's sequence and clock against the host's: a reboot (sequence from 10 back to
    1) or a clock step (t_us jumps while the sequence advances by one) raises its reason at
    the next read, once; host stalls, bursts, lost samples and late samples do not."""
    clock = Clock()
    link = FakeLink(clock)
    link.open()
    s, seen = Sample(), []
    for seq, t_us, dt_ms in steady(10) + tail:
        clock.t_ns += dt_ms * MS
        link.inbox.append(SampleMsg(seq, t_us, 0.1, 0.0, FLAG_ARMED))
        try:
            link.read(s)
        except HalRigFaultError as e:
            seen.append(str(e))
    assert len(seen) == bool(reason) and all(r.startswith(reason) for r in seen), seen


def test_the_rig_clock_wrapping_is_not_a_step() -> None:
    clock = Clock()
    link = FakeLink(clock)
    link.open()
    s = Sample()
    for seq, t_us, dt_ms in steady(20, 1, (1 << 32) - 50_000):
        clock.t_ns += dt_ms * MS
        link.inbox.append(SampleMsg(seq, t_us, 0.1, 0.0, FLAG_ARMED))
        link.read(s)


def sample(flags: int = FLAG_ARMED, u_v: float = 1.0, t_ns: int = 0) -> Sample:
    s = Sample()
    s.status, s.y_v, s.rig_flags, s.u_applied_v, s.t_ns = STATUS_OK, 0.0, flags, u_v, t_ns
    return s


def test_watchdog_trip_after_arming_is_a_fault_at_once() -> None:
    m = RigMonitor(SafetyConfig())
    m.wrote(1.0)
    assert m.check(sample(FLAG_WATCHDOG), 0) == ""  # a trip left from before: not armed yet
    assert m.check(sample(), 0) == ""
    assert m.check(sample(FLAG_WATCHDOG), 0).startswith("rig watchdog tripped: ")


def test_not_armed_for_mismatch_samples_is_a_fault() -> None:
    m = RigMonitor(SafetyConfig(rig_mismatch_samples=4))
    m.wrote(1.0)
    assert m.check(sample(), 0) == ""
    reasons = [m.check(sample(0), 0) for _ in range(4)]
    assert reasons[:3] == ["", "", ""] and reasons[3].startswith("rig not armed: ")
    assert "after it was armed" in reasons[3]


def test_applied_input_off_the_written_ones_is_a_fault() -> None:
    m = RigMonitor(SafetyConfig(rig_mismatch_samples=3))
    for u in (1.0, 1.25, 1.5):
        m.wrote(u)
        assert m.check(sample(u_v=u - 0.25), 0) == ""  # one period behind: fine
    out = [m.check(sample(u_v=2.2), 0) for _ in range(3)]
    assert out[:2] == ["", ""] and out[2].startswith("rig applies another input: ")
    assert m.check(sample(u_v=1.4), 0) == ""  # back inside: the count restarts
    assert m.check(sample(u_v=math.nan), 0) == ""


def test_old_samples_for_age_samples_in_a_row_are_a_fault() -> None:
    m = RigMonitor(SafetyConfig())
    now = 100 * MS
    assert m.check(sample(-1, t_ns=now - 20 * MS), now) == ""
    assert m.check(sample(-1, t_ns=now - 5 * MS), now) == ""  # a fresh one resets
    out = [m.check(sample(-1, t_ns=now - 13 * MS), now) for _ in range(3)]
    assert out[2].startswith("sample age: 13.0 ms old when used (limit 12.0 ms)")
    assert m.max_age_ns == 20 * MS
