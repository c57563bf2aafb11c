"""Real-time knobs and clocks: behaviour only (no timing assertions)."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import time

import pytest

from maglev_rt.runtime.clock import RealClock, VirtualClock
from maglev_rt.runtime.rt import apply_realtime, release_realtime


def test_permitted_knobs_are_applied_and_refused_ones_warn_once() -> None:
    before = os.sched_getaffinity(0)
    try:
        rep = apply_realtime(timer_slack_ns=1, cpu_affinity=(min(before),), gc_freeze=True,
                             switch_interval_s=0.0002)
        assert any("timer slack" in a for a in rep.applied)
        assert any("CPU affinity" in a for a in rep.applied)
        assert any("gc frozen" in a for a in rep.applied)
        assert sys.getswitchinterval() == pytest.approx(0.0002)
        assert gc.isenabled()
        bad = apply_realtime(cpu_affinity=(4096,))
        assert len(bad.warnings) == 1 and "4096" in bad.warnings[0]
    finally:
        release_realtime(gc_freeze=True)
        os.sched_setaffinity(0, before)
    assert sys.getswitchinterval() == pytest.approx(0.005)


def test_sched_fifo_in_a_child_process() -> None:
    """SCHED_FIFO applies to the calling thread; try it in a child, not in pytest."""
    code = ("from maglev_rt.runtime.rt import apply_realtime; import os;"
            "r = apply_realtime(sched_fifo=True, fifo_priority=10);"
            "print('FIFO' if os.sched_getscheduler(0) == os.SCHED_FIFO else 'OTHER', r.warnings)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30).stdout
    if os.geteuid() == 0:
        assert out.startswith("FIFO") or "could not switch to SCHED_FIFO" in out
    else:
        assert "could not switch to SCHED_FIFO" in out


def test_real_clock_sleep_spin_never_returns_early() -> None:
    clock = RealClock("sleep-spin", 0.0002)
    for _ in range(20):
        deadline = clock.now_ns() + 1_000_000
        clock.sleep_until(deadline)
        assert clock.now_ns() >= deadline


def test_virtual_clock_jumps_and_never_goes_back() -> None:
    c = VirtualClock()
    c.sleep_until(5_000_000)
    assert c.now_ns() == 5_000_000
    c.sleep_until(1_000)
    assert c.now_ns() == 5_000_000
    t0 = time.perf_counter()
    c.sleep_until(10**15)  # a virtual day passes at once
    assert time.perf_counter() - t0 < 1.0 and c.now_ns() == 10**15


def test_unknown_wake_strategy_is_refused() -> None:
    with pytest.raises(ValueError, match="sleep-spin"):
        RealClock("busy")
