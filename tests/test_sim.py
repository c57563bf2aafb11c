"""Behavioural tests of hal.sim.SimRig (virtual clock throughout, no wall-clock asserts; the
last test stalls a real-clock daemon)."""

from __future__ import annotations

import itertools
import json
import math
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.base import (
    STATUS_INVALID,
    STATUS_OK,
    STATUS_STALE,
    Device,
    HalReadError,
    HalRigFaultError,
    HalWriteError,
    Sample,
)
from hal.sim import FAULT_KINDS, MAX_GAP_S, SimRig
from maglev_rt.control.plant import PlantParams, accel_v_per_s2, equilibrium_u_v, linearise
from tests.conftest import default_device
from tests.test_signals import wait_state

ROOT = Path(__file__).resolve().parents[1]

PERIOD_NS = 5_000_000
P = PlantParams()
U_BAR = equilibrium_u_v(P, 0.0)


class VirtualClock:
    """A clock you advance by hand (ns)."""

    def __init__(self) -> None:
        self.t_ns = 0

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, dt_ns: int = PERIOD_NS) -> None:
        self.t_ns += dt_ns


def make_rig(**kw: object) -> tuple[SimRig, VirtualClock]:
    """An open simulated rig on a virtual clock; its watchdog off unless asked (the tests
    of the plant command it once and read for a long time)."""
    kw.setdefault("watchdog_s", 0.0)
    clock = VirtualClock()
    rig = default_device("sim", now_ns=clock, **kw)  # type: ignore[arg-type]
    rig.open()
    rig.advance_to_now()  # the simulation starts now (else: at the first read or write)
    return rig, clock


def run_reads(rig: SimRig, clock: VirtualClock, n: int) -> list[float]:
    s = Sample()
    out = []
    for _ in range(n):
        clock.advance()
        rig.read(s)
        out.append(rig.y_true_v)
    return out


def test_is_a_device_named_sim() -> None:
    rig, _ = make_rig()
    assert isinstance(rig, Device) and rig.name == "sim"


def test_equilibrium_stays_put_then_unstable_growth_rate() -> None:
    rig, clock = make_rig()
    assert rig.u_applied_v == pytest.approx(U_BAR, abs=1e-15)
    ys = run_reads(rig, clock, 100)  # 0.5 s at u_bar
    assert max(abs(y) for y in ys) < 1e-6
    # small perturbation: grows like exp(sqrt(alpha) t)
    rig, clock = make_rig(initial_y_v=1e-5, initial_u_v=U_BAR)
    ys = run_reads(rig, clock, 60)
    growth = math.log(ys[59] / ys[39]) / (20 * PERIOD_NS * 1e-9)
    a_c, _ = linearise(P, 0.0)
    assert growth == pytest.approx(math.sqrt(a_c[1, 0]), rel=0.02)
    assert ys[59] > 1e-3  # it does drift away (downwards: larger y)


def _trajectory(max_step_s: float, commands: list[float]) -> np.ndarray:
    rig, clock = make_rig(initial_y_v=2e-3, max_step_s=max_step_s, floor_y_v=None)
    s = Sample()
    out = []
    for u in commands:
        clock.advance()
        rig.read(s)
        rig.write(u)
        out.append((rig.y_true_v, rig.ydot_true_v_per_s))
    return np.array(out)


def test_rk4_converges() -> None:
    rng = np.random.default_rng(5)
    cmds = (U_BAR + rng.uniform(-0.5, 0.5, 40)).tolist()
    a = _trajectory(0.0005, cmds)
    b = _trajectory(0.00025, cmds)
    scale = np.max(np.abs(a), axis=0)
    assert np.max(np.abs(a[:, 0] - b[:, 0])) < 1e-7 * scale[0]
    assert np.max(np.abs(a[:, 1] - b[:, 1])) < 1e-7 * scale[1]


def test_matches_independent_integration_of_plant_accel() -> None:
    """RK4 + continuous slew vs scipy on maglev_rt.control.plant.accel_v_per_s2 (with k_scale)."""
    k_scale = 0.95
    pp = P.scaled_k(k_scale)
    rig, clock = make_rig(k_scale=k_scale, initial_y_v=0.0, floor_y_v=None)
    cmds = [U_BAR + 0.3, U_BAR + 0.3, U_BAR - 0.4, 9.0, U_BAR, U_BAR + 0.1] * 3
    s = Sample()
    t_w, u_from, target = 0.0, U_BAR, U_BAR
    x = np.array([0.0, 0.0])

    def u_of(t: float) -> float:
        dur = abs(target - u_from) / 50.0
        e = t - t_w
        return target if e >= dur else u_from + math.copysign(50.0, target - u_from) * e

    for k, u in enumerate(cmds):
        t0, t1 = k * 0.005, (k + 1) * 0.005
        # split at the ramp end, as the physics has a kink there
        t_end_ramp = t_w + abs(target - u_from) / 50.0
        knots = [t0, *([t_end_ramp] if t0 < t_end_ramp < t1 else []), t1]
        for ta, tb in itertools.pairwise(knots):
            sol = scipy.integrate.solve_ivp(
                lambda t, z: [z[1], accel_v_per_s2(pp, z[0], u_of(t))],
                (ta, tb), x, rtol=1e-11, atol=1e-13, method="DOP853",
            )
            x = sol.y[:, -1]
        clock.advance()
        rig.read(s)
        assert rig.y_true_v == pytest.approx(x[0], abs=1e-8)  # RK4 error ~1.5e-9
        assert rig.ydot_true_v_per_s == pytest.approx(x[1], abs=5e-7)  # ~5e-8
        assert rig.u_applied_v == pytest.approx(u_of(t1), abs=1e-12)
        rig.write(u)
        u_from, target, t_w = u_of(t1), min(max(u, -3.0), 5.0), t1


@settings(max_examples=40, deadline=None)
@given(
    mode=st.sampled_from(["continuous-slew", "per-sample-limiter"]),
    cmds=st.lists(st.floats(-20.0, 20.0), min_size=1, max_size=40),
    gaps=st.lists(st.integers(1, 4 * PERIOD_NS), min_size=40, max_size=40),
)
def test_saturation_and_slew_always_respected(
    mode: str, cmds: list[float], gaps: list[int]
) -> None:
    rig, clock = make_rig(actuator=mode, floor_y_v=None)
    s = Sample()
    u_prev = rig.u_applied_v
    for u, gap in zip(cmds, gaps, strict=False):
        # a few reads at irregular times between writes
        for part in (gap // 3, gap - gap // 3):
            clock.advance(part)
            rig.read(s)
            ua = rig.u_applied_v
            assert -3.0 <= ua <= 5.0
            if mode == "continuous-slew":
                assert abs(ua - u_prev) <= 50.0 * part * 1e-9 + 1e-12
            else:
                assert ua == u_prev  # held between writes
            u_prev = ua
        before = rig.u_applied_v
        rig.write(u)
        after = rig.u_applied_v
        assert -3.0 <= after <= 5.0
        assert rig.u_command_v == u
        if mode == "continuous-slew":
            assert rig.u_target_v == min(max(u, -3.0), 5.0)
            assert after == before  # the write itself does not jump
        else:
            assert abs(after - before) <= 50.0 * 0.005 + 1e-12
            sat = min(max(u, -3.0), 5.0)
            assert after == pytest.approx(min(max(sat, before - 0.25), before + 0.25))
        u_prev = after


def test_continuous_slew_reaches_step_after_exactly_du_over_slew() -> None:
    rig, clock = make_rig(initial_u_v=2.0)
    clock.advance(3 * PERIOD_NS)
    rig.write(3.0)  # du = 1 V at 50 V/s: 20 ms
    t_w = clock.t_ns
    clock.t_ns = t_w + 10_000_000
    rig.advance_to_now()
    assert rig.u_applied_v == pytest.approx(2.5, abs=1e-12)
    clock.t_ns = t_w + 20_000_000 - 1
    rig.advance_to_now()
    assert rig.u_applied_v < 3.0
    clock.t_ns = t_w + 20_000_000
    rig.advance_to_now()
    assert rig.u_applied_v == 3.0
    clock.advance(PERIOD_NS)
    rig.advance_to_now()
    assert rig.u_applied_v == 3.0
    # saturation first: 9 V -> 5 V, 2 V more: 40 ms
    rig.write(9.0)
    t_w = clock.t_ns
    clock.t_ns = t_w + 40_000_000 - 1
    rig.advance_to_now()
    assert rig.u_applied_v < 5.0
    clock.t_ns = t_w + 40_000_000
    rig.advance_to_now()
    assert rig.u_applied_v == 5.0


def test_per_sample_limiter_zoh_steps() -> None:
    rig, clock = make_rig(actuator="per-sample-limiter", initial_u_v=2.0)
    applied = []
    for _ in range(6):
        clock.advance()
        rig.write(3.2)
        applied.append(rig.u_applied_v)
        clock.advance(PERIOD_NS // 2)
        rig.advance_to_now()
        assert rig.u_applied_v == applied[-1]  # held
    assert applied == pytest.approx([2.25, 2.5, 2.75, 3.0, 3.2, 3.2])


def test_noise_seeded_reproducible_and_block_independent() -> None:
    def readings(seed: int, block: int) -> np.ndarray:
        rig, clock = make_rig(noise_std_v=0.01, seed=seed, noise_block=block)
        s = Sample()
        out = []
        for _ in range(3000):
            clock.advance()
            rig.read(s)
            out.append(s.y_v - rig.y_true_v)
        return np.array(out)

    a = readings(7, 4096)
    assert np.array_equal(a, readings(7, 4096))
    np.testing.assert_allclose(a, readings(7, 13), atol=1e-15)
    assert not np.allclose(a, readings(8, 4096))
    assert np.std(a[:200]) == pytest.approx(0.01, rel=0.2)
    assert np.std(a) == pytest.approx(0.01, rel=0.05)
    assert abs(np.mean(a)) < 0.001
    rig, clock = make_rig()
    s = Sample()
    clock.advance()
    rig.read(s)
    assert s.y_v == rig.y_true_v  # no noise by default


def test_sensor_clipping() -> None:
    rig, clock = make_rig(sensor_min_v=-2.0, sensor_max_v=2.0, initial_y_v=0.01, initial_u_v=U_BAR)
    s = Sample()
    for _ in range(200):
        clock.advance()
        rig.read(s)
    assert rig.on_floor and rig.y_true_v == 2.5
    assert s.y_v == 2.0 and s.status == STATUS_OK


def test_k_scale_changes_equilibrium() -> None:
    # nominal u_bar does not hold a 10 % weaker magnet: the sphere falls
    rig, clock = make_rig(k_scale=0.9)
    assert rig.u_applied_v == pytest.approx(U_BAR)  # initial input is the nominal one
    ys = run_reads(rig, clock, 60)
    assert ys[-1] > 0.1
    u_eq = equilibrium_u_v(P.scaled_k(0.9), 0.0)
    assert u_eq > U_BAR + 0.2
    rig, clock = make_rig(k_scale=0.9, initial_u_v=u_eq)
    ys = run_reads(rig, clock, 60)
    assert max(abs(y) for y in ys) < 1e-6


def test_floor_then_magnet_stops() -> None:
    rig, clock = make_rig(initial_y_v=0.01, initial_u_v=U_BAR)
    run_reads(rig, clock, 100)
    assert rig.on_floor and not rig.touched_magnet
    assert rig.y_true_v == 2.5 and rig.ydot_true_v_per_s == 0.0
    assert rig.counters()["floor_contacts"] == 1
    run_reads(rig, clock, 20)  # rests on the support
    assert rig.on_floor and rig.y_true_v == 2.5
    rig.write(5.0)  # full current: lifts off and flies to the magnet
    ys = run_reads(rig, clock, 200)
    assert not rig.on_floor
    assert min(ys[:20]) < 2.5
    assert rig.touched_magnet
    assert rig.y_true_v == P.y0_v and rig.ydot_true_v_per_s == 0.0
    rig.write(-3.0)  # stuck for good
    run_reads(rig, clock, 50)
    assert rig.touched_magnet and rig.y_true_v == P.y0_v
    assert rig.counters()["magnet_contact"] == 1


def test_no_floor_option() -> None:
    rig, clock = make_rig(initial_y_v=0.01, initial_u_v=U_BAR, floor_y_v=None, sensor_max_v=100.0)
    run_reads(rig, clock, 100)
    assert rig.y_true_v > 2.5 and not rig.on_floor


def test_virtual_clock_and_irregular_reads() -> None:
    rig, clock = make_rig(initial_y_v=1e-3)
    s = Sample()
    for k in range(1, 5):
        clock.advance()
        rig.read(s)
        assert s.t_ns == clock.t_ns and s.seq == k - 1 and s.status == STATUS_OK
        assert rig.t_s == pytest.approx(k * 0.005, abs=1e-15)
    irregular, clock2 = make_rig(initial_y_v=1e-3)
    for dt in (1_300_000, 7_000_000, 1, 11_699_999):
        clock2.advance(dt)
        irregular.read(s)
    assert clock2.t_ns == clock.t_ns
    assert irregular.y_true_v == pytest.approx(rig.y_true_v, rel=1e-9)
    assert irregular.ydot_true_v_per_s == pytest.approx(rig.ydot_true_v_per_s, rel=1e-8)
    # a clock that does not move: nothing happens, samples keep coming
    y = irregular.y_true_v
    irregular.read(s)
    assert irregular.y_true_v == y and s.seq == 4


def test_idle_integrates_to_now_so_the_read_only_adds_the_rest() -> None:
    """``idle`` (called by the loop while it waits) moves the physics to now; the read then
    integrates only what is left, and the trajectory is that of reads alone."""
    rig, clock = make_rig(initial_y_v=1e-3)
    ref, clock_ref = make_rig(initial_y_v=1e-3)
    s = Sample()
    rig.idle()  # before the first read the simulation clock has not started: no-op
    assert rig.counters()["rk4_substeps"] == 0
    rig.read(s)
    ref.read(s)
    for k in range(1, 21):
        clock.advance(4_800_000)
        rig.idle()
        assert rig.t_s == pytest.approx(k * 0.005 - 0.0002, abs=1e-12)
        steps = rig.counters()["rk4_substeps"]
        clock.advance(200_000)
        rig.read(s)
        assert rig.counters()["rk4_substeps"] - steps == 1  # not a period's ten
        clock_ref.advance()
        ref.read(s)
    assert rig.y_true_v == pytest.approx(ref.y_true_v, rel=1e-9)
    assert rig.ydot_true_v_per_s == pytest.approx(ref.ydot_true_v_per_s, rel=1e-8)
    rig.close()
    rig.idle()  # after close: nothing, no error


def test_real_clock_smoke() -> None:
    with default_device("sim") as rig:
        s = Sample()
        rig.read(s)
        rig.read(s)
        assert s.seq == 1 and s.status == STATUS_OK and math.isfinite(s.y_v)


def test_open_close_honest() -> None:
    clock = VirtualClock()
    rig = default_device("sim", now_ns=clock)
    s = Sample()
    with pytest.raises(HalReadError):
        rig.read(s)
    with pytest.raises(HalWriteError):
        rig.write(U_BAR)
    assert rig.t_s == 0.0
    rig.open()
    clock.advance()
    rig.read(s)  # the simulation starts here, not at open()
    assert rig.t_s == 0.0
    clock.advance()
    rig.read(s)
    rig.close()
    rig.close()
    with pytest.raises(HalReadError):
        rig.read(s)
    clock.advance()
    rig.open()  # time went on while closed
    assert rig.t_s == pytest.approx(0.010)
    with pytest.raises(HalWriteError, match="non-finite"):
        rig.write(math.nan)


def test_constructor_validation() -> None:
    with pytest.raises(ValueError, match=r"actuator.*slew_v_per_s"):
        default_device("sim", actuator="instant", slew_v_per_s=0.0)
    with pytest.raises(ValueError, match="initial u"):
        default_device("sim", initial_u_v=6.0)
    with pytest.raises(ValueError, match="below the floor"):
        default_device("sim", initial_y_v=3.0)


def _reads(rig: SimRig, clock: VirtualClock, n: int) -> list[tuple[float, int, int, int]]:
    out = []
    s = Sample()
    for _ in range(n):
        clock.advance()
        rig.read(s)
        out.append((s.y_v, s.t_ns, s.seq, s.status))
    return out


def test_fault_nan_after_reads_and_count() -> None:
    rig, clock = make_rig()
    rig.inject_fault("nan", after_reads=2, count=3)
    r = _reads(rig, clock, 7)
    flags = [math.isnan(y) for y, *_ in r]
    assert flags == [False, False, True, True, True, False, False]
    assert all(st_ == STATUS_OK for *_, st_ in r)
    assert [q for _, _, q, _ in r] == list(range(7))
    assert rig.counters()["faulted_reads"] == 3 and rig.counters()["faults_injected"] == 1


def test_fault_out_of_range() -> None:
    rig, clock = make_rig(sensor_max_v=2.0)
    rig.inject_fault("out_of_range", count=1)
    rig.inject_fault("out_of_range", after_reads=0, count=1)  # replaces, same schedule
    assert [y for y, *_ in _reads(rig, clock, 2)] == [3.0, pytest.approx(0.0, abs=1e-6)]
    rig.inject_fault("out_of_range", value_v=-12.5)  # forever
    assert {y for y, *_ in _reads(rig, clock, 5)} == {-12.5}


def test_fault_stale_repeats_previous_sample() -> None:
    rig, clock = make_rig(noise_std_v=0.01)
    rig.inject_fault("stale", after_reads=1, count=2)
    r = _reads(rig, clock, 4)
    assert r[1] == (r[0][0], r[0][1], r[0][2], STATUS_STALE)
    assert r[2] == r[1]
    assert r[3][3] == STATUS_OK and r[3][2] == r[0][2] + 1 and r[3][1] == clock.t_ns


def test_fault_invalid() -> None:
    rig, clock = make_rig()
    rig.inject_fault("invalid", after_reads=1)  # forever
    r = _reads(rig, clock, 4)
    assert [x[3] for x in r] == [STATUS_OK, STATUS_INVALID, STATUS_INVALID, STATUS_INVALID]
    assert [x[2] for x in r] == [0, 1, 2, 3]
    rig.clear_faults()
    assert _reads(rig, clock, 1)[0][3] == STATUS_OK


def test_fault_read_error_physics_goes_on() -> None:
    rig, clock = make_rig(initial_y_v=1e-3)
    rig.inject_fault("read_error", after_reads=1, count=2)
    s = Sample()
    clock.advance()
    rig.read(s)
    for _ in range(2):
        clock.advance()
        with pytest.raises(HalReadError, match="injected"):
            rig.read(s)
    assert rig.t_s == pytest.approx(0.015)
    clock.advance()
    rig.read(s)
    assert s.seq == 1 and s.status == STATUS_OK


def test_fault_write_error_command_not_applied() -> None:
    rig, clock = make_rig(initial_u_v=2.0, actuator="per-sample-limiter")
    rig.inject_fault("write_error", after_reads=1, count=1)
    rig.write(2.1)  # before the first read: fine
    _reads(rig, clock, 1)
    with pytest.raises(HalWriteError, match="injected"):
        rig.write(2.2)
    assert rig.u_applied_v == 2.1 and rig.u_command_v == 2.1
    rig.write(2.2)
    assert rig.u_applied_v == pytest.approx(2.2)
    assert rig.counters()["faulted_writes"] == 1 and rig.counters()["writes"] == 3


def test_fault_priority_and_bad_kind() -> None:
    rig, clock = make_rig()
    rig.inject_fault("nan", count=2)
    rig.inject_fault("invalid", count=1)
    r = _reads(rig, clock, 3)
    assert r[0][3] == STATUS_INVALID and not math.isnan(r[0][0])  # invalid shown first
    assert math.isnan(r[1][0]) and r[1][3] == STATUS_OK  # both counted the first read
    assert not math.isnan(r[2][0])
    with pytest.raises(ValueError, match="expected one of"):
        rig.inject_fault("gremlin", 0)
    with pytest.raises(ValueError, match="count"):
        rig.inject_fault("nan", 0, count=0)
    assert set(FAULT_KINDS) == {"nan", "out_of_range", "stale", "read_error",
                                "write_error", "invalid", "stuck", "delay"}


@pytest.mark.parametrize("mode", ["continuous-slew", "per-sample-limiter"])
def test_read_and_write_allocate_nothing(mode: str) -> None:
    rig, clock = make_rig(actuator=mode, noise_std_v=0.01, noise_block=256,
                          initial_y_v=1e-4, floor_y_v=None, sensor_max_v=1e6)
    s = Sample()
    cmds = (U_BAR + 0.3 * np.sin(np.arange(2500) * 0.05)).tolist()
    def step(u: float) -> None:
        clock.advance()
        rig.read(s)
        rig.write(u)

    for u in cmds[:500]:
        step(u)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for u in cmds[500:]:
            step(u)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 400


def test_plant_does_not_evolve_between_open_and_the_first_cycle() -> None:
    """A slow start-up (here 10 s between open and the first read) loses nothing: with the
    plant 10 % weaker than the model, u_bar would drop the sphere in well under a second."""
    clock = VirtualClock()
    rig = default_device("sim", now_ns=clock, k_scale=0.9)
    rig.open()
    clock.advance(10_000_000_000)
    s = Sample()
    rig.read(s)
    assert s.y_v == 0.0 and rig.ydot_true_v_per_s == 0.0 and rig.t_s == 0.0


def test_sphere_on_its_support_rests_with_the_coil_off_until_lifted() -> None:
    rig, clock = make_rig(initial_y_v=2.5, floor_y_v=2.5)
    assert rig.on_floor and rig.u_applied_v == -3.0  # u_min: coil off
    ys = run_reads(rig, clock, 100)
    assert all(y == 2.5 for y in ys) and rig.on_floor
    rig.write(5.0)  # full current lifts it off the support
    ys = run_reads(rig, clock, 40)
    assert not rig.on_floor and ys[-1] < 2.4


# ----------------------------------------------------------------------------- real-time gaps


def test_a_gap_between_reads_is_integrated_and_an_uncontrolled_sphere_falls() -> None:
    """On the real clock a read integrates the time since the last one, whatever it was:
    2 s without a command from 1 mV below the equilibrium is a sphere on its support."""
    rig, clock = make_rig(initial_y_v=1e-3, initial_u_v=U_BAR)
    s = Sample()
    clock.advance()
    rig.read(s)
    assert abs(s.y_v - 1e-3) < 1e-3
    clock.advance(2_000_000_000)
    rig.read(s)
    assert s.y_v == 2.5 and rig.on_floor and rig.t_s == pytest.approx(2.005)


def test_a_long_gap_integrates_its_last_second_in_bounded_substeps() -> None:
    rig, clock = make_rig(initial_y_v=1e-3, initial_u_v=U_BAR)
    s = Sample()
    clock.advance(3600 * 1_000_000_000)  # an hour: a suspended host
    rig.read(s)
    steps = rig.counters()["rk4_substeps"]
    assert steps <= round(MAX_GAP_S / 0.0005) + 2, steps  # the last second only
    assert rig.on_floor and s.y_v == 2.5 and rig.t_s == pytest.approx(3600.0)


def test_the_rig_watchdog_turns_the_coil_off_after_a_gap_in_the_commands() -> None:
    """From the first write on, a gap of more than ``watchdog_s`` between writes is the
    rig's watchdog: the coil goes off at that instant (the sphere falls), the next read
    raises the rig fault once, and a command takes over again."""
    rig, clock = make_rig(initial_y_v=1e-3, initial_u_v=U_BAR, watchdog_s=0.05)
    s = Sample()
    for _ in range(20):  # commanded: no trip
        clock.advance()
        rig.read(s)
        rig.write(U_BAR)
    assert rig.counters()["watchdog_trips"] == 0
    clock.advance(200_000_000)  # 200 ms without a command
    with pytest.raises(HalRigFaultError, match=r"rig watchdog: no command for 200 ms \(watchdog 50 ms\)"):
        rig.read(s)
    assert rig.u_applied_v == -3.0 and rig.on_floor and rig.counters()["watchdog_trips"] == 1
    clock.advance()
    rig.read(s)  # reported once
    rig.write(U_BAR)
    clock.advance()
    rig.read(s)
    assert rig.u_applied_v > -3.0 and rig.counters()["watchdog_trips"] == 1


def test_no_watchdog_before_the_first_command_or_with_watchdog_s_0() -> None:
    for kw, writes in (({"watchdog_s": 0.05}, False), ({"watchdog_s": 0.0}, True)):
        rig, clock = make_rig(initial_y_v=2.5, floor_y_v=2.5, **kw)
        s = Sample()
        if writes:
            rig.write(-3.0)
        clock.advance(1_000_000_000)
        rig.read(s)
        assert rig.counters()["watchdog_trips"] == 0


def test_a_daemon_sigstopped_for_2_s_on_the_real_clock_loses_the_sphere(tmp_path: Path) -> None:
    """``maglev-rt run`` on the simulated rig in real time, frozen by SIGSTOP for 2 s while
    levitating (noise-free, as in issue 27: it used to resume with exit 0): the rig's
    watchdog turned the coil off 50 ms into the stall, the sphere fell, and the resumed
    loop faults (exit 4) naming the watchdog."""
    cfg = tmp_path / "stop.toml"
    cfg.write_text(f'[control]\nsocket_path = "{tmp_path / "ctl.sock"}"\n'
                   "[telemetry]\nenabled = false\n")
    stats = tmp_path / "stats.json"
    p = subprocess.Popen([sys.executable, "-m", "maglev_rt.cli", "run", "--config", str(cfg),
                          "--duration", "20", "--quiet", "--stats-json", str(stats)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t_end = time.monotonic() + 20
        while not (tmp_path / "ctl.sock").exists():
            assert time.monotonic() < t_end and p.poll() is None
            time.sleep(0.05)
        wait_state(tmp_path / "ctl.sock", "running")
        time.sleep(1.0)
        p.send_signal(signal.SIGSTOP)
        time.sleep(2.0)
        p.send_signal(signal.SIGCONT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.kill()
    assert p.returncode == 4, out
    d = json.loads(stats.read_text())
    assert d["faults"][0].startswith("rig watchdog: no command for 2"), d["faults"]
    assert d["device"]["watchdog_trips"] >= 1
    assert d["skipped_periods"] >= 390 and d["final_state"] == "safe"


def test_i0_scale_changes_the_equilibrium_like_the_driver_bias() -> None:
    """A driver whose bias current is 10 % low needs more input to hold the sphere: the
    nominal u_bar lets it fall, the mismatched plant's own equilibrium holds it."""
    from dataclasses import replace
    rig, clock = make_rig(i0_scale=0.9)
    assert run_reads(rig, clock, 60)[-1] > 0.1
    u_eq = equilibrium_u_v(replace(P, i0_a=P.i0_a * 0.9), 0.0)
    assert u_eq > U_BAR + 0.2
    rig, clock = make_rig(i0_scale=0.9, initial_u_v=u_eq)
    assert max(abs(y) for y in run_reads(rig, clock, 60)) < 1e-6


def test_sensor_gain_and_offset_map_the_reading_not_the_plant() -> None:
    """The reading is sensor_gain * y + sensor_offset_v; the physics (y_true_v) is the same."""
    a, ca = make_rig(initial_y_v=0.5, initial_u_v=equilibrium_u_v(P, 0.5))
    b, cb = make_rig(initial_y_v=0.5, initial_u_v=equilibrium_u_v(P, 0.5), sensor_gain=1.05,
                     sensor_offset_v=-0.1)
    sa, sb = Sample(), Sample()
    for _ in range(20):
        ca.advance()
        cb.advance()
        a.read(sa)
        b.read(sb)
        assert b.y_true_v == a.y_true_v
        assert sb.y_v == pytest.approx(1.05 * sa.y_v - 0.1, abs=1e-12)
        assert b.y_clean_v == sb.y_v


def test_input_delay_shifts_the_response_by_the_delay() -> None:
    """With input_delay_s = one period, a command acts one period later: the trajectory is
    the undelayed one shifted by a period (the driver's ramp starts at the arrival)."""
    cmds = [U_BAR + 0.3] * 10 + [U_BAR - 0.3] * 10
    out = {}
    for delay in (0.0, PERIOD_NS * 1e-9):
        rig, clock = make_rig(initial_y_v=0.0, floor_y_v=None, input_delay_s=delay)
        s = Sample()
        ys = []
        for u in cmds:
            clock.advance()
            rig.read(s)
            rig.write(u)
            ys.append(rig.y_true_v)
        clock.advance()
        rig.read(s)
        ys.append(rig.y_true_v)
        out[delay] = np.array(ys)
    plain, late = out[0.0], out[PERIOD_NS * 1e-9]
    assert np.all(np.abs(late[:2]) < 1e-12) and abs(plain[1]) > 1e-4  # nothing acts before
    np.testing.assert_allclose(late[2:], plain[1:-1], rtol=0, atol=1e-9)


def test_mismatch_knobs_are_checked() -> None:
    for kw, msg in (({"i0_scale": -0.1}, "i0_scale"), ({"sensor_gain": 0.0}, "sensor_gain"),
                    ({"input_delay_s": 0.2}, "input_delay_s")):
        with pytest.raises(ValueError, match=msg):
            make_rig(**kw)


def test_start_input_plant_holds_a_mismatched_sphere_where_model_lets_it_move() -> None:
    """``start_input = "plant"``: the driver starts on the mismatched plant's own
    equilibrium, so the sphere stays put; ``"model"`` (the paper's start) lets it fall."""
    for start, moves in (("plant", False), ("model", True)):
        rig, clock = make_rig(initial_y_v=0.0, k_scale=0.8, i0_scale=0.9, start_input=start)
        y = run_reads(rig, clock, 40)[-1]
        assert (abs(y) > 0.05) == moves, (start, y)
    with pytest.raises(ValueError, match="start_input"):
        make_rig(start_input="held")
