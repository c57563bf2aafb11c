"""The daemon in virtual time: tracking, determinism, limits, deadline monitor, supervisor."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maglev_rt.config import Config, with_overrides
from maglev_rt.config.schema import RigConfig
from maglev_rt.control.qp import INFEASIBLE, PATH_FALLBACK, SOLVED, PiqpSolver, QpData, QpSolver
from maglev_rt.runtime.actuator import ActuatorLimiter
from maglev_rt.runtime.session import EXIT_FAULT, EXIT_OK, Session, build_session, summarise
from maglev_rt.runtime.supervisor import LANDING, RAMP_DOWN, SAFE

STEP_V = 0.25  # 50 V/s * 5 ms
SUMMARY_KEYS = {"cycles", "period_s", "duration_s", "deadline_misses", "fallbacks",
                "lateness_us", "cycle_us", "qp_us", "qp_paths", "faults", "final_state",
                "rms_tracking_error_v"}


def assert_written_within_limits(s: Session, u_min: float = -3.0, u_max: float = 5.0) -> None:
    """Every written voltage is saturated and rate-limited, whatever happened."""
    u = s.stats.retained("u_v")
    assert np.all(u >= u_min - 1e-12) and np.all(u <= u_max + 1e-12)
    du = np.diff(np.concatenate([[s.stats.retained("u_v")[0] - s.stats.retained("du_v")[0]], u]))
    assert np.all(np.abs(du) <= STEP_V + 1e-12), np.abs(du).max()


def run(cfg: Config, duration_s: float, **kw: object) -> Session:
    s = build_session(cfg, "virtual", duration_s, **kw)  # type: ignore[arg-type]
    s.run()
    assert_written_within_limits(s, cfg.rig.u_min_v, cfg.rig.u_max_v)
    return s


def test_default_profile_is_tracked_and_summary_has_every_key() -> None:
    s = run(Config(), 9.0)
    d = summarise(s)
    assert d.keys() >= SUMMARY_KEYS
    assert d["final_state"] == "safe" and d["faults"] == [] and s.exit_code == EXIT_OK
    assert d["stop_reason"].startswith("end of run")
    # rho = 8 (docs/robustness.md: 36 mV here, the paper's rho = 1 gave 26 mV)
    assert d["rms_tracking_error_v"] < 0.04
    t, y, r = (s.stats.retained(k) for k in ("t_s", "y_v", "r_v"))
    for t_check, r_want in ((3.9, 0.2), (6.9, -0.2), (8.9, 0.0)):
        i = int(np.searchsorted(t, t_check))
        assert r[i] == r_want and abs(y[i] - r_want) < 0.005
    assert d["qp_paths"]["warm"] > 0.9 * d["cycles"] - 200


def test_same_run_twice_gives_identical_trajectories() -> None:
    cfg = with_overrides(Config(), {"hal.sim.noise_std_v": 0.005, "hal.sim.seed": 7,
                                    "estimator.kind": "kalman"})
    a, b = run(cfg, 3.0), run(cfg, 3.0)
    for k in ("y_v", "u_v", "u_cmd_v", "r_v", "qp_path"):
        np.testing.assert_array_equal(a.stats.retained(k), b.stats.retained(k))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                          st.floats(-10, 10)), min_size=1, max_size=200),
       st.floats(-3, 5))
def test_limiter_never_violates_saturation_or_slew(requests: list[float], u0: float) -> None:
    lim = ActuatorLimiter(RigConfig(), 0.005, u0)
    prev = lim.u_v
    for req in requests:
        u = lim.limit(req)
        assert -3.0 <= u <= 5.0 and math.isfinite(u)
        assert abs(u - prev) <= STEP_V + 1e-12
        prev = u


class GarbageSolver(QpSolver):
    """A test double answering random (often absurd) moves, sometimes failing."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self.rng = np.random.default_rng(seed)

    def _setup(self, data: QpData) -> None:
        pass

    def _solve(self) -> int:
        self.x[:] = self.rng.normal(0.0, 3.0, self.x.size) * (self.rng.random() < 0.9)
        return SOLVED if self.rng.random() < 0.8 else INFEASIBLE


@pytest.mark.parametrize("seed", range(6))
def test_written_voltage_is_limited_for_random_controller_outputs(seed: int) -> None:
    cfg = with_overrides(Config(), {"deadline.fault_after_misses": 1000})
    s = run(cfg, 1.0, solver=GarbageSolver(seed))
    assert s.stats.count > 10  # the sphere may fall: the limits hold through the fault too


class SlowSolver(PiqpSolver):
    """piqp that reports a solve time of ``late_ns`` from call ``after`` on (0 before, so a
    loaded machine never makes an earlier solve late)."""

    def __init__(self, after: int, late_ns: int = 10_000_000, status: int = SOLVED) -> None:
        super().__init__()
        self.after, self.late_ns, self.forced = after, late_ns, status
        self.calls = 0

    def solve(self) -> int:
        st = super().solve()
        self.calls += 1
        self.solve_ns = 0
        if self.calls > self.after:
            self.solve_ns = self.late_ns
            self.status = st = self.forced
        else:  # on time by construction: a loaded machine must not add misses of its own
            self.solve_ns = 0
        return st


@pytest.mark.parametrize(("status", "reason"), [(SOLVED, "qp_late"), (INFEASIBLE, "qp_failed")])
def test_deadline_monitor_falls_back_then_faults_and_lands(status: int, reason: str) -> None:
    cfg = with_overrides(Config(), {"deadline.fault_after_misses": 8,
                                    "reference.profile": [{"t_s": 0.0, "r_v": 0.1}]})
    s = run(cfg, 3.0, solver=SlowSolver(after=100, status=status), enforce_deadlines=True)
    d = summarise(s)
    assert d["fallbacks"][reason] == 8  # exactly the streak, then the fault
    assert s.exit_code == EXIT_FAULT and d["faults"][0].startswith("deadline: 8 consecutive")
    path, state = s.stats.retained("qp_path"), s.stats.retained("state")
    first_fb = int(np.flatnonzero(path == PATH_FALLBACK)[0])
    assert first_fb == 100
    # the sensor is still trusted: land under control (closed form), then ramp, then safe
    kinds = [(e.state_from, e.state_to) for e in s.supervisor.events]
    assert ("running", "landing") in kinds and ("landing", "ramp_down") in kinds
    assert s.supervisor.state == SAFE and s.stats.retained("u_v")[-1] == -3.0
    assert np.any(state == LANDING)


@pytest.mark.parametrize(("kind", "expect"), [
    ("nan", "sensor: 3 consecutive bad samples"),
    ("out_of_range", "sensor: 3 consecutive bad samples"),
    ("invalid", "sensor: 3 consecutive bad samples"),
    ("stale", "stale data"),
    ("read_error", "HAL read error x3"),
    ("write_error", "HAL write error"),
])
def test_supervisor_faults_ramp_at_once(kind: str, expect: str) -> None:
    cfg = Config()
    s = build_session(cfg, "virtual", 3.0)
    s.device.inject_fault(kind, after_reads=200)  # type: ignore[attr-defined]
    s.run()
    assert_written_within_limits(s)
    assert s.exit_code == EXIT_FAULT
    assert s.supervisor.fault_reason.startswith(expect), s.supervisor.fault_reason
    states = s.stats.retained("state")
    t_fault = next(e.cycle for e in s.supervisor.events if e.kind == "fault")
    limit = {"stale": int(cfg.safety.stale_timeout_s / cfg.loop.period_s) + 1,
             "write_error": 0}.get(kind, cfg.safety.bad_sensor_samples - 1)
    assert 199 <= t_fault <= 200 + limit + 1  # write faults count from the 200th read
    assert LANDING not in states  # the sensor is not trusted: no landing
    assert RAMP_DOWN in states and s.supervisor.state == SAFE
    if kind != "write_error":
        u = s.stats.retained("u_v")
        ramp = u[t_fault:]
        assert np.all(np.diff(ramp) <= 1e-12)  # monotone down to the safe value
        assert ramp[-1] == cfg.safety.safe_u_v


def test_envelope_fault_when_the_sphere_leaves_it() -> None:
    # the paper's 5.2: its rho, its step as a step, the derivative: falls without the constraint
    cfg = with_overrides(Config(), {"controller.rate_constraint": False,
                                    "controller.rho": 1.0, "reference.rate_limit_v_per_s": 0.0,
                                    "estimator.kind": "derivative",
                                    "reference.profile": [{"t_s": 0.0, "r_v": 0.9}]})
    s = run(cfg, 2.0)
    assert s.exit_code == EXIT_FAULT and s.supervisor.fault_reason.startswith("envelope")


def test_steady_state_loop_body_retains_nothing() -> None:
    cfg = with_overrides(Config(), {"reference.profile": [{"t_s": 0.0, "r_v": 0.1}],
                                    "estimator.kind": "kalman"})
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

    cycles(400)  # settle; every cache and active set met
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        cycles(3000)
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert now - base < 1024, f"{now - base} bytes kept over 3000 cycles"
    assert peak - base < 8192, f"peak {peak - base} bytes"
    assert len(s.supervisor.events) == 1  # only the start transition


def test_the_simulated_physics_run_while_the_loop_waits_not_in_the_read() -> None:
    """On the real clock (sleep-spin) the loop calls ``device.idle()`` in the busy-wait of
    each cycle that was not already late; the simulated rig integrates there, so its read
    integrates only the time since (``tests/test_sim.py`` checks the physics are the
    same). A cycle woken late skips it (the read then integrates the whole period)."""
    cfg = with_overrides(Config(), {"safety.start": "wait"})
    s = build_session(cfg, "real", 0.5)
    rig = s.device
    in_idle = []
    idle = rig.idle

    def counted() -> None:
        before = rig.counters()["rk4_substeps"]
        idle()
        in_idle.append(rig.counters()["rk4_substeps"] - before)

    rig.idle = counted  # type: ignore[method-assign]
    s.run()
    assert 0 < len(in_idle) <= s.stats.count
    assert sum(in_idle) > 0


def test_read_errors_while_ramping_down_after_a_normal_stop_are_not_a_fault() -> None:
    cfg = with_overrides(Config(), {"safety.landing_y_v": 0.0})  # landed at once
    s = build_session(cfg, "virtual", 1.0)
    s.device.inject_fault("read_error", after_reads=205)  # type: ignore[attr-defined]
    s.run()
    assert_written_within_limits(s)
    assert s.exit_code == EXIT_OK and s.supervisor.state == SAFE
    assert s.stats.retained("u_v")[-1] == cfg.safety.safe_u_v
    assert any(e.kind == "info" and "HAL read error during ramp_down" in e.reason
               for e in s.supervisor.events)


@pytest.mark.parametrize("kind", ["derivative", "kalman"])
def test_a_few_stale_samples_are_bridged_by_prediction(kind: str) -> None:
    cfg = with_overrides(Config(), {"estimator.kind": kind})
    s = build_session(cfg, "virtual", 2.0)
    s.device.inject_fault("stale", after_reads=205, count=2)  # type: ignore[attr-defined]
    s.run()
    assert s.exit_code == EXIT_OK and not s.supervisor.fault_reason
    ydot = s.stats.retained("ydot_v_per_s")
    # the step at t = 1 s has the sphere moving at 205, 206: no zero-speed glitch
    assert abs(ydot[205]) > 0.1 and abs(ydot[206]) > 0.1
