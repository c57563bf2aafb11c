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
    m = RigMonitor(SafetyConfig(), 0.005, 50.0)
    m.wrote(1.0)
    assert m.check(sample(FLAG_WATCHDOG), 0) == ""  # a trip left from before: not armed yet
    assert m.check(sample(), 0) == ""
    assert m.check(sample(FLAG_WATCHDOG), 0).startswith("rig watchdog tripped: ")


def test_not_armed_for_mismatch_samples_is_a_fault() -> None:
    m = RigMonitor(SafetyConfig(rig_mismatch_samples=4), 0.005, 50.0)
    m.wrote(1.0)
    assert m.check(sample(), 0) == ""
    reasons = [m.check(sample(0), 0) for _ in range(4)]
    assert reasons[:3] == ["", "", ""] and reasons[3].startswith("rig not armed: ")
    assert "after it was armed" in reasons[3]


def test_applied_input_off_the_written_ones_is_a_fault() -> None:
    m = RigMonitor(SafetyConfig(rig_mismatch_samples=3), 0.005, 50.0)
    for u in (1.0, 1.25, 1.5):
        m.wrote(u)
        assert m.check(sample(u_v=u - 0.25), 0) == ""  # one period behind: fine
    out = [m.check(sample(u_v=2.2), 0) for _ in range(3)]
    assert out[:2] == ["", ""] and out[2].startswith("rig applies another input: ")
    assert m.check(sample(u_v=1.4), 0) == ""  # back inside: the count restarts
    assert m.check(sample(u_v=math.nan), 0) == ""


def test_old_samples_for_age_samples_in_a_row_are_a_fault() -> None:
    m = RigMonitor(SafetyConfig(), 0.005, 50.0)
    now = 100 * MS
    assert m.check(sample(-1, t_ns=now - 20 * MS), now) == ""
    assert m.check(sample(-1, t_ns=now - 5 * MS), now) == ""  # a fresh one resets
    out = [m.check(sample(-1, t_ns=now - 13 * MS), now) for _ in range(3)]
    assert out[2].startswith("sample age: 13.0 ms old when used (limit 12.0 ms)")
    assert m.max_age_ns == 20 * MS


def ramp_against_a_rig(rate_v_per_s: float, stuck_at: int | None = None) -> tuple[str, int, int]:
    """The capture's ramp from the boot value -3 V to 5 V, written one full slew step
    (0.25 V) per cycle, and every third period twice (a sample later than the clock's
    grace: a stale cycle, then the late sample's own): 66 V/s against the rig's 50. The
    rig (period 5 ms, its ``seq`` one per period) receives each command 1 ms after it is
    written and slews toward it at ``rate_v_per_s``; from sample ``stuck_at`` on its
    driver holds what it applies. The first fault reason ("" for none), its sample, and
    the longest run of samples farther than the tolerance from all three last written
    (what the check alone allowed before it modelled the slew)."""
    m = RigMonitor(SafetyConfig(), 0.005, 50.0)
    u_rig, target, written = -3.0, -3.0, -3.0
    pending: list[tuple[int, float]] = []  # (arrival at the rig, us; input)
    last3: list[float] = []
    run = longest = 0
    for k in range(1, 80):
        for t_us in range((k - 1) * 5000, k * 5000, 100):  # the rig's driver, 0.1 ms steps
            while pending and pending[0][0] <= t_us:
                target = pending.pop(0)[1]
            if stuck_at is None or k < stuck_at:
                d = max(-rate_v_per_s * 1e-4, min(rate_v_per_s * 1e-4, target - u_rig))
                u_rig += d
        s = sample(u_v=u_rig)
        s.seq = k
        why = m.check(s, 0)
        if why:
            return why, k, longest
        outside = bool(last3) and all(abs(u_rig - w) > 0.3 for w in last3)
        run = run + 1 if outside else 0
        longest = max(longest, run)
        for _ in range(2 if k % 3 == 0 else 1):
            written = min(written + 0.25, 5.0)
            m.wrote(written)
            last3 = [written, *last3][:3]
            pending.append((k * 5000 + 1000, written))
    return "", 0, longest


def test_a_rig_slewing_behind_a_ramp_written_faster_than_its_slew_is_no_fault() -> None:
    """The case of the capture from rest on a loaded machine: the rig follows every command
    at its 50 V/s and lags the faster ramp by up to 2 V; the daemon's check knows the
    slew, so no fault, where the written inputs alone are left for 20 samples and more."""
    why, _, longest = ramp_against_a_rig(50.0)
    assert why == ""
    assert longest >= 2 * SafetyConfig().rig_mismatch_samples  # the old check's fault


@pytest.mark.parametrize(("rate_v_per_s", "stuck_at"), [(50.0, 12), (25.0, None)])
def test_a_rig_applying_another_input_during_the_ramp_is_a_fault(
        rate_v_per_s: float, stuck_at: int | None) -> None:
    """A driver that stops following mid-ramp, or one that follows at half the slew the
    rig promises: the input it applies leaves the slew-limited approach, a fault within
    rig_mismatch_samples plus the periods the slew allowance covers."""
    why, k, _ = ramp_against_a_rig(rate_v_per_s, stuck_at)
    assert why.startswith("rig applies another input: u_applied="), why
    assert k <= (stuck_at or 1) + 2 * SafetyConfig().rig_mismatch_samples, k
