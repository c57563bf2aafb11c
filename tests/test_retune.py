"""Live retuning (``ctl set KEY=VALUE``): validated off the control thread, swapped in at a
cycle boundary without a bump, audited, read back with ``ctl get``."""

from __future__ import annotations

import json
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.control.mpc import MpcController
from maglev_rt.runtime.retune import SETTABLE, Retuner
from maglev_rt.runtime.session import Session, build_session
from maglev_rt.services.audit import config_history
from tests.test_cli import ctl, start, wait_for, wait_running, write_config

AT_REST = [{"t_s": 0.0, "r_v": 0.2}]


_DEADLINE: dict[int, int] = {}  # id(session) -> its next deadline, ns


def session(**over: Any) -> Session:
    """A virtual-time session driven cycle by cycle (:func:`cycles`), at rest, with integral
    action (eta = 0.1) on the derivative estimator and rho = 1: the settings these swaps were
    designed with (the defaults moved to the Kalman filter's disturbance state, rho = 8)."""
    cfg = with_overrides(Config(), {"controller.eta": 0.1, "telemetry.enabled": False,
                                    "estimator.kind": "derivative", "controller.rho": 1.0,
                                    "reference.profile": AT_REST, **over})
    s = build_session(cfg, "virtual", None, stats_capacity=8192)
    _DEADLINE[id(s)] = s.clock.now_ns()
    s.loop.start(_DEADLINE[id(s)])
    return s


def cycles(s: Session, n: int) -> None:
    loop, clock = s.loop, s.clock
    d = _DEADLINE[id(s)]
    for _ in range(n):
        clock.sleep_until(d)
        loop.cycle(d)
        d += loop.period_ns
    _DEADLINE[id(s)] = d


def col(s: Session, name: str) -> np.ndarray:
    return s.stats.col[name][:s.stats.count]


@pytest.mark.parametrize("match", [True, False])
def test_a_weight_is_in_force_from_the_next_cycle_without_a_bump(match: bool) -> None:
    """The sphere at rest at 0.2 V with integral action; rho 1 -> 20 published between two
    cycles is the controller of the very next cycle. With the integral state matched (the
    new controller's first move equals the old one's) nothing moves: |du| and |y - r| stay
    at rounding level. The same swap carrying z as it is (``match=False``, the naive
    transfer) does bump: the check below can fail."""
    s = session()
    cycles(s, 600)
    k = s.loop.cycles
    swap = Retuner(s).prepare("controller.rho", 20.0)
    assert not isinstance(swap, str)
    swap._match = match
    s.loop.pending_swap = swap
    cycles(s, 1)
    assert swap.cycle == k and s.loop.controller is swap.controller
    assert s.loop.controller.settings.rho == 20.0 and s.loop.pending_swap is None
    cycles(s, 300)
    du = np.abs(col(s, "du_v")[k:])
    dy = np.abs(col(s, "y_v")[k:] - 0.2)
    if match:
        assert du.max() < 1e-9 and dy.max() < 1e-9, (du.max(), dy.max())
    else:
        assert du.max() > 1e-5 and dy.max() > 1e-4, (du.max(), dy.max())


def test_horizons_and_limits_change_during_a_step_within_the_slew_limit() -> None:
    """Mid-step (0.2 -> 0.6 V), N 20 -> 30 then M 4 -> 6 then y_max_v 2.0 -> 1.5: each swap
    continues the plan (its first moves) and the integral state; the written move stays
    within the slew limit, no fault, and the step still settles at the new level."""
    s = session(**{"reference.profile": [{"t_s": 0.0, "r_v": 0.2}, {"t_s": 1.0, "r_v": 0.6}]})
    rt = Retuner(s)
    cycles(s, 205)
    for key, value in (("controller.prediction_horizon", 30),
                       ("controller.control_horizon", 6), ("controller.y_max_v", 1.5)):
        swap = rt.prepare(key, value)
        assert not isinstance(swap, str), swap
        s.loop.pending_swap = swap
        cycles(s, 3)
        s.cfg = swap.cfg
    c = s.loop.controller
    assert isinstance(c, MpcController) and c.plan_v.size == 6
    assert c.settings.prediction_horizon == 30 and c.settings.y_max_v == 1.5
    cycles(s, 600)
    slew = s.cfg.rig.slew_v_per_s * s.cfg.loop.period_s
    assert np.abs(col(s, "du_v")).max() <= slew + 1e-12
    assert not s.supervisor.fault_reason
    assert abs(col(s, "y_v")[-1] - 0.6) < 1e-3


def test_the_kalman_filter_is_rebuilt_with_its_state() -> None:
    """estimator.measurement_std_v 0.01 -> 0.05 on a Kalman filter with its disturbance
    state: the new filter starts from the old one's estimate (y, dy/dt, d continuous
    across the swap) and its gain is the new noise's."""
    s = session(**{"estimator.kind": "kalman", "estimator.disturbance": True,
                   "hal.sim.k_scale": 0.9})
    cycles(s, 800)
    old = s.loop.estimator
    k = s.loop.cycles
    swap = Retuner(s).prepare("estimator.measurement_std_v", 0.05)
    assert not isinstance(swap, str)
    s.loop.pending_swap = swap
    cycles(s, 50)
    new = s.loop.estimator
    assert new is swap.estimator and new is not old
    assert new.gain[0] < old.gain[0]  # noisier sensor: trusted less
    d = col(s, "d_v")
    assert abs(d[k - 1]) > 1e-3  # the mismatch was learnt ...
    assert abs(d[k] - d[k - 1]) < 1e-4  # ... and kept across the swap
    assert np.abs(col(s, "du_v")[k:]).max() < 1e-4 and not s.supervisor.fault_reason


def test_the_default_controller_swaps_without_a_bump() -> None:
    """The default configuration (the Kalman filter's disturbance state, no integral):
    rho 8 -> 20 at rest moves nothing beyond rounding."""
    s = session(**{"estimator.kind": Config().estimator.kind,
                   "controller.rho": Config().controller.rho, "controller.eta": 0.0})
    cycles(s, 600)
    k = s.loop.cycles
    s.loop.pending_swap = Retuner(s).prepare("controller.rho", 20.0)
    cycles(s, 300)
    assert s.loop.controller.settings.rho == 20.0
    du = np.abs(col(s, "du_v")[k:])
    dy = np.abs(col(s, "y_v")[k:] - 0.2)
    assert du.max() < 1e-7 and dy.max() < 1e-7, (du.max(), dy.max())


@pytest.mark.parametrize("key,value,needle", [
    ("controller.model", "derived", "not settable while running; settable keys: "
     + ", ".join(SETTABLE)),
    ("controller.nope", 1, "not settable while running"),
    ("controller.rho", -1.0, "controller.rho = -1.0: must be > 0"),
    ("controller.control_horizon", 50, "must be >= 1 and <= 20"),
    ("controller.rho", "much", "controller.rho"),
    ("estimator.measurement_std_v", 0.02, "only the kalman estimator uses it"),
])
def test_refused_values_give_their_reason(key: str, value: Any, needle: str) -> None:
    s = session()
    cycles(s, 10)
    why = Retuner(s).prepare(key, value)
    assert isinstance(why, str) and needle in why, why
    assert s.loop.pending_swap is None


def test_output_limits_that_would_exclude_the_setpoint_in_force_are_refused() -> None:
    s = session()
    cycles(s, 10)
    s.reference.override_v = 1.58
    why = Retuner(s).prepare("controller.y_max_v", 1.55)
    assert isinstance(why, str) and "setpoint in force, 1.58 V" in why, why


def test_set_then_get_on_a_running_virtual_loop() -> None:
    """The loop on its own thread (virtual time): set waits for the swap and reports its
    cycle; get reads the value in force and when it was set; any other key reads too."""
    cfg = with_overrides(Config(), {"telemetry.enabled": False, "reference.repeat": True,
                                    "reference.profile": [*AT_REST, {"t_s": 1.0, "r_v": 0.3}]})
    s = build_session(cfg, "virtual", None, stats_capacity=4096)
    t = threading.Thread(target=s.run)
    t.start()
    try:
        rt = Retuner(s)
        while s.stats.count < 100:
            time.sleep(0.001)
        got = rt.set("controller.rho", 20)
        assert isinstance(got, dict), got
        assert got["was"] == Config().controller.rho and got["value"] == 20.0 and got["cycle"] >= 100
        assert rt.get("controller.rho") == {"key": "controller.rho", "value": 20.0,
                                            "since_cycle": got["cycle"], "settable": True}
        assert rt.get("controller.eta")["since_cycle"] is None  # type: ignore[index]
        assert rt.get("loop.period_s")["value"] == 0.005  # type: ignore[index]
        assert rt.get("controller.nope") == "unknown config key 'controller.nope'"
        assert s.cfg.controller.rho == 20.0 and s.controller is s.loop.controller
    finally:
        s.loop.stop_request = "test stop"
        t.join(60)
    assert not s.supervisor.fault_reason


def test_the_cycle_with_a_pending_swap_allocates_nothing() -> None:
    """What the control thread does for a swap (take the references, continue the plan and
    the integral state, copy the filter's state) keeps no memory: tracemalloc over the
    swap cycle and the 400 after it, the new controller's first solves included (its warm
    start was made on the socket thread), as over any 400 cycles."""
    s = session(**{"estimator.kind": "kalman", "estimator.disturbance": True})
    cycles(s, 400)
    for key, value in (("controller.rho", 5.0), ("estimator.process_std_v_per_s2", 80.0)):
        swap = Retuner(s).prepare(key, value)
        assert not isinstance(swap, str)
        s.loop.pending_swap = swap
        tracemalloc.start()
        try:
            base, _ = tracemalloc.get_traced_memory()
            cycles(s, 401)
            now, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert swap.cycle >= 400 and s.loop.controller is swap.controller
        assert now - base < 1024, f"{now - base} bytes kept"
        assert peak - base < 8192, f"peak {peak - base} bytes"


def test_ctl_set_on_a_running_real_clock_daemon(tmp_path: Path) -> None:
    """``ctl set controller.rho=20`` on a real-clock daemon: in force from a cycle it names,
    an audit line with who asked, ``ctl get`` reads it back, a refused value is exit 2 with
    its reason, ``ctl status`` shows the last set and the counted polls; the change is a
    ``[config]`` event in the recording (its config history) and the summary counts the
    polls."""
    from maglev_rt.services.recording import read_recording

    cfg = write_config(tmp_path, "[reference]\nprofile = [{t_s = 0.0, r_v = 0.2}]\n"
                       "[controller]\neta = 0.1\nrho = 1.0\n[loop]\nsched_fifo = true\n")
    cfg.write_text(cfg.read_text().replace("enabled = false", "grpc = false"))
    rrd, stats = tmp_path / "run.rrd", tmp_path / "s.json"
    p = start(cfg, "--duration", "30", "--quiet", "--record", str(rrd), "--stats-json",
              str(stats))
    try:
        wait_for(tmp_path / "ctl.sock", 60)
        wait_running(cfg)
        ok = ctl(cfg, "set", "controller.rho=20")
        assert ok.returncode == 0, ok.stderr
        assert ok.stdout.startswith("controller.rho = 20 (was 1), in force from cycle ")
        cycle = int(ok.stdout.split()[-1])
        got = ctl(cfg, "get", "controller.rho")
        assert got.stdout.strip() == f"controller.rho = 20 (set at cycle {cycle})"
        bad = ctl(cfg, "set", "controller.rho=-1")
        assert bad.returncode == 2 and "controller.rho = -1: must be > 0" in bad.stderr
        assert ctl(cfg, "set", "controller.model=derived").returncode == 2
        st = json.loads(ctl(cfg, "status", "--json").stdout)["status"]
        assert st["last_set"].startswith(f"set controller.rho = 20.0 (was 1.0), in force "
                                         f"from cycle {cycle} at t = ")
        assert "by pid " in st["last_set"] and st["status_polls"] >= 2
        assert ctl(cfg, "stop").returncode == 0
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out
    line = next(ln for ln in out.splitlines() if "[config]" in ln)
    assert f"ctl set controller.rho = 20.0 (was 1.0), in force from cycle {cycle}" in line
    assert "[pid " in line and ", uid " in line
    assert "ctl status:" not in out  # polls are counted, not logged
    assert config_history(read_recording(rrd).events) == [(cycle, "controller.rho", "20.0")]
    d = json.loads(stats.read_text())
    assert d["ctl_status_polls"] >= 3 and d["event_counts"]["ctl_refused"] == 2
    assert d["faults"] == []


def test_ctl_set_usage_errors_are_exit_2() -> None:
    from maglev_rt.services.control_client import ctl_main

    assert ctl_main(["set", "controller.rho"], "/nonexistent/ctl.sock") == 2
    assert ctl_main(["set", "controller.rho=nan"], "/nonexistent/ctl.sock") == 2
    assert ctl_main(["get"], "/nonexistent/ctl.sock") == 2
