"""``controller.model = "scheduled"``: the bank, the switching, the loop, the staircase."""

from __future__ import annotations

import json
import tomllib
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from maglev_rt.cli import main
from maglev_rt.config import Config, ConfigError, load_config, parse_config, with_overrides
from maglev_rt.control.plant import PlantParams, prediction_model
from maglev_rt.control.qp import WarmStartSolver, make_solver
from maglev_rt.control.scheduled import ScheduledMpc, schedule_points
from maglev_rt.runtime.session import build_session, mpc_settings

ROOT = Path(__file__).resolve().parents[1]
STAIRCASE = ROOT / "docs" / "examples" / "staircase.toml"


def bank(eta: float = 0.1) -> ScheduledMpc:
    cfg = with_overrides(Config(), {"controller.eta": eta})
    return ScheduledMpc(PlantParams(), schedule_points(-2.0, 2.0, 0.25), 0.005,
                        mpc_settings(cfg, 0.005), lambda: make_solver("piqp"), 0.0)


def test_schedule_points_cover_the_envelope() -> None:
    np.testing.assert_allclose(schedule_points(-2.0, 2.0, 0.25), np.arange(-2.0, 2.01, 0.25))
    p = schedule_points(-1.0, 1.3, 0.5)
    assert p[0] == -1.0 and p[-1] == 1.3 and np.all(np.diff(p) <= 0.5 + 1e-12)


def test_each_member_is_the_derived_model_of_its_point_with_its_equilibrium_input() -> None:
    b = bank()
    for y, c in zip(b.points_v, b.members, strict=True):
        m = prediction_model(PlantParams(), float(y), 0.005, "derived")
        np.testing.assert_array_equal(c.model.bd, m.bd)
        assert c.model.u_bar_v == m.u_bar_v and c.model.y_bar_v == y
    assert b.members[0].model.u_bar_v < b.members[-1].model.u_bar_v  # further down: more current
    assert [b.index_for(r) for r in (-3.0, -1.9, 0.0, 0.13, 1.87, 1.9, 9.0)] == [0, 0, 8, 9, 15, 16, 16]


def test_switching_carries_integral_state_plan_and_warm_start() -> None:
    b = bank()
    y, u = 0.0, b.members[8].model.u_bar_v
    for _ in range(30):  # hold at 0: z, the plan and an active set build up
        b.step(y, 0.0, u, 0.05)
        b.commit()  # applied (as the loop does): the plan and z move
        b.integrate()
    old = b.current
    assert b.active == 8 and old.z != 0.0
    z, plan, pos = old.z, old.plan_v.copy(), old._plan_pos
    assert isinstance(old.solver, WarmStartSolver)
    active_set = old.solver.active_rows()
    assert active_set.size
    b._switch(12)
    new = b.current
    assert new is b.members[12] and b.solver is new.solver and b.model is new.model
    assert new.z == z and np.array_equal(new.plan_v, plan) and new._plan_pos == pos
    assert isinstance(new.solver, WarmStartSolver)
    assert np.array_equal(new.solver.active_rows(), active_set)
    # the reference decides: a step to 1.0 V switches on the next step, once
    b2 = bank()
    for r in (0.0, 0.0, 1.0, 1.0, 1.0):
        b2.step(0.0, 0.0, b2.members[8].model.u_bar_v, r)
    assert b2.active == 12 and b2.switches == 1


def test_scheduling_by_the_measured_gap_follows_the_sphere_not_the_reference() -> None:
    cfg = with_overrides(Config(), {"controller.eta": 0.1})
    b = ScheduledMpc(PlantParams(), schedule_points(-2.0, 2.0, 0.25), 0.005,
                     mpc_settings(cfg, 0.005), lambda: make_solver("piqp"), 0.0,
                     by_measured=True)
    u = b.members[8].model.u_bar_v
    b.step(0.0, 0.0, u, 1.0)
    assert b.active == 8  # the sphere is still at 0 V
    b.step(0.6, 0.0, u, 1.0)
    assert b.active == 10 and b.switches == 1
    s = build_session(with_overrides(Config(), {"controller.model": "scheduled",
                                                "controller.schedule_by": "measured",
                                                "telemetry.enabled": False}), "virtual", 1.0)
    assert s.controller.by_measured  # type: ignore[union-attr]


def test_schedule_spacing_wider_than_the_envelope_is_a_config_error() -> None:
    with pytest.raises(ConfigError) as e:
        parse_config(tomllib.loads('[controller]\nmodel = "scheduled"\n'
                                   "schedule_spacing_v = 5.0\n"), "x")
    assert any(p.path == "controller.schedule_spacing_v" for p in e.value.problems)


def test_staircase_with_the_scheduled_model_exits_0_without_fault(tmp_path: Path) -> None:
    cfg = tmp_path / "stair.toml"
    cfg.write_text(STAIRCASE.read_text() + f'\n[telemetry]\nenabled = false\n[control]\n'
                   f'socket_path = "{tmp_path / "s"}"\n')
    for model in ("scheduled", "paper"):  # the fixed paper model reported beside it
        text = cfg.read_text().replace('model = "scheduled"', f'model = "{model}"')
        cfg.write_text(text)
        stats = tmp_path / f"{model}.json"
        assert main(["run", "--clock", "virtual", "--duration", "13", "--config", str(cfg),
                     "--stats-json", str(stats), "--quiet"]) == 0
        d = json.loads(stats.read_text())
        assert d["faults"] == [] and d["final_state"] == "safe"


def test_scheduled_staircase_overshoot_below_10_percent_on_every_step() -> None:
    from maglev_rt.services.tune import run_one, step_table

    cfg = with_overrides(load_config(STAIRCASE), {"estimator.kind": "oracle",
                                                   "telemetry.enabled": False})
    m = run_one(cfg, 13.0)
    steps = step_table(*m["trace"])
    assert len(steps) == 12 and not m["fault"]
    assert max(s["overshoot_pct"] for s in steps) < 10.0
    assert all(s["settling_s"] is not None for s in steps)


def test_scheduled_loop_allocates_nothing_across_switches() -> None:
    """A repeated staircase: once every member met its active sets (first cycle of the
    profile), a whole second cycle, twelve switches included, keeps no memory."""
    cfg = with_overrides(load_config(STAIRCASE), {"reference.repeat": True,
                                                   "estimator.kind": "kalman",
                                                   "telemetry.enabled": False})
    s = build_session(cfg, "virtual", None, stats_capacity=8192)
    loop, clock = s.loop, s.clock
    deadline = clock.now_ns()
    loop.start(deadline)
    period = loop.period_ns

    def cycles(n: int) -> None:
        nonlocal deadline
        for _ in range(n):
            clock.sleep_until(deadline)
            loop.cycle(deadline)
            deadline += period

    cycles(2 * 2400 + 100)  # two cycles of the 12 s profile: every cache met
    switches = s.controller.switches  # type: ignore[union-attr]
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        cycles(2400)
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert s.controller.switches - switches >= 12  # type: ignore[union-attr]
    assert now - base < 1024, f"{now - base} bytes kept over 2400 cycles"
    assert peak - base < 8192, f"peak {peak - base} bytes"
    assert not s.supervisor.fault_reason
