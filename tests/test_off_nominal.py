"""Off the nominal path, in virtual time: start from rest, every stop lands, setpoints at the
envelope's edge, degraded solves, the backup switch and anti-windup (issue 10).

Each fault case is one test named after it; docs/faults.md lists them with their figures.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from maglev_rt.cli import _setpoint_fn
from maglev_rt.config import Config, with_overrides
from maglev_rt.control.mpc import MpcController
from maglev_rt.control.qp import FAILED, INFEASIBLE, MAX_ITER, SOLVED, PiqpSolver, make_solver
from maglev_rt.runtime.session import EXIT_FAULT, EXIT_OK, Session, build_session, summarise
from maglev_rt.runtime.supervisor import CAPTURING, LANDING, RAMP_DOWN, RUNNING, SAFE
from tests.test_daemon import assert_written_within_limits
from tools.anti_windup import step_response

ON_SUPPORT = {"hal.sim.initial_y_v": 2.5, "telemetry.enabled": False}


def run(over: dict[str, Any], duration_s: float, **kw: Any) -> Session:
    cfg = with_overrides(Config(), {"telemetry.enabled": False, **over})
    s = build_session(cfg, "virtual", duration_s, **kw)
    s.run()
    assert_written_within_limits(s, cfg.rig.u_min_v, cfg.rig.u_max_v)
    return s


def reasons(s: Session) -> list[str]:
    return [f"{e.state_from}->{e.state_to}: {e.reason}" for e in s.supervisor.events]


def first_row(s: Session, state: int) -> int:
    return int(np.flatnonzero(s.stats.retained("state") == state)[0])


# ----------------------------------------------------------------------- start from rest


def test_start_on_the_support_is_captured_and_tracks_the_default_profile() -> None:
    s = run(ON_SUPPORT, 15.0)
    d = summarise(s)
    ev = reasons(s)
    assert s.exit_code == EXIT_OK and d["final_state"] == "safe", ev
    assert ev[0].startswith("starting->capturing: resting at y=2.500 V")
    assert ev[1].startswith("capturing->running: captured at")
    assert any("landing->ramp_down: landed" in e for e in ev)
    assert d["rms_tracking_error_v"] < 0.06
    # the sphere lay on its support with the coil off, and was lifted under control
    u, y = s.stats.retained("u_v"), s.stats.retained("y_v")
    assert u[0] == pytest.approx(-3.0, abs=0.25 + 1e-9) and y[0] == 2.5
    # bumpless hand-over: the MPC's first move continues the capture law's input
    i = first_row(s, RUNNING)
    assert abs(u[i] - u[i - 1]) < 0.02
    assert np.max(np.abs(y[i:i + 200] - s.stats.retained("r_v")[i:i + 200])) < 0.02
    # the reference profile starts at the hand-over: its steps are all tracked
    t_run = s.stats.retained("t_s")[i]
    for dt, r_want in ((3.9, 0.2), (6.9, -0.2), (8.9, 0.0)):
        k = int(np.searchsorted(s.stats.retained("t_s"), t_run + dt))
        assert s.stats.retained("r_v")[k] == r_want and abs(y[k] - r_want) < 0.01


@pytest.mark.parametrize("k_scale", [0.9, 1.1])
def test_start_on_the_support_with_a_mismatched_magnet_is_captured(k_scale: float) -> None:
    s = run({**ON_SUPPORT, "hal.sim.k_scale": k_scale, "hal.sim.noise_std_v": 0.01}, 10.0)
    assert s.exit_code == EXIT_OK, reasons(s)
    assert any("capturing->running" in e for e in reasons(s))


def test_capture_hand_over_with_integral_action_and_a_weaker_magnet_is_bumpless() -> None:
    """The MPC's z starts where its first move holds the capture law's input: without it
    (z = 0) the first moves hit the 0.25 V rate limit and the error reaches 0.16 V."""
    s = run({**ON_SUPPORT, "hal.sim.k_scale": 0.9, "controller.eta": 0.1}, 10.0)
    assert s.exit_code == EXIT_OK
    i = first_row(s, RUNNING)
    u, y, r = (s.stats.retained(k) for k in ("u_v", "y_v", "r_v"))
    assert np.max(np.abs(np.diff(u[i - 1:i + 5]))) < 0.02
    assert np.max(np.abs(y[i:i + 200] - r[i:i + 200])) < 0.02


def test_start_on_the_support_with_the_scheduled_bank_is_captured() -> None:
    s = run({**ON_SUPPORT, "controller.model": "scheduled", "controller.eta": 0.1,
             "hal.sim.k_scale": 0.9}, 12.0)
    assert s.exit_code == EXIT_OK and summarise(s)["rms_tracking_error_v"] < 0.06
    i = first_row(s, RUNNING)
    assert abs(np.diff(s.stats.retained("u_v")[i - 1:i + 1])[0]) < 0.02


def test_start_on_the_support_with_start_wait_faults_after_the_start_timeout() -> None:
    s = run({**ON_SUPPORT, "safety.start": "wait"}, 5.0)
    assert s.exit_code == EXIT_FAULT
    assert s.supervisor.fault_reason.startswith("start: y=2.500 V not inside the envelope")
    assert CAPTURING not in s.stats.retained("state")


def test_capture_timeout_when_the_magnet_cannot_lift_the_sphere() -> None:
    s = run({**ON_SUPPORT, "hal.sim.k_scale": 0.5}, 20.0)  # half the force: it never lifts
    assert s.exit_code == EXIT_FAULT, reasons(s)
    assert s.supervisor.fault_reason.startswith("capture: not at 0.000 V within 6.00 s")
    assert s.supervisor.state == SAFE and s.stats.retained("u_v")[-1] == -3.0


def test_stop_while_capturing_above_the_landing_point_lands_with_the_capture_law() -> None:
    s = run(ON_SUPPORT, 3.5)  # the capture reference is at 2.5 - 0.5 * 3.5 = 0.75 V
    ev = reasons(s)
    assert s.exit_code == EXIT_OK, ev
    assert any("capturing->landing: stop: end of run" in e and "capture law" in e for e in ev)
    assert any("landing->ramp_down: landed" in e for e in ev)


def test_stop_while_capturing_below_the_landing_point_ramps_at_once() -> None:
    s = run(ON_SUPPORT, 1.0)  # capture reference at 2.0 V: below landing_y_v = 1.5 V
    ev = reasons(s)
    assert s.exit_code == EXIT_OK
    assert any(e.startswith("capturing->ramp_down: stop: end of run") for e in ev)


def test_plant_does_not_evolve_before_the_first_cycle() -> None:
    """A weaker plant at u_bar falls at once: the first cycle must still see it at rest."""
    cfg = with_overrides(Config(), {"hal.sim.k_scale": 0.9, "telemetry.enabled": False})
    s = build_session(cfg, "virtual", 2.0)
    s.clock.sleep_until(s.clock.now_ns() + 2_000_000_000)  # a slow start-up: 2 s
    s.run()
    assert s.stats.retained("y_v")[0] == 0.0 and s.exit_code == EXIT_OK


# ----------------------------------------------------------------------- every stop lands

STAIRCASE = [{"t_s": float(i), "r_v": -0.2 * i} for i in range(10)]  # 0 .. -1.8 V


def test_stop_while_tracking_minus_1_8_v_lands() -> None:
    # -1.8 V is inside the envelope (the default margin of 0.4 V refuses it as a setpoint)
    s = run({"reference.profile": STAIRCASE, "safety.setpoint_margin_v": 0.1}, 11.0)
    ev = reasons(s)
    assert s.exit_code == EXIT_OK, ev
    assert not any("timeout" in e for e in ev)
    assert any("running->landing: stop: end of run" in e for e in ev)
    assert any("landing->ramp_down: landed at y=1.4" in e or "landed at y=1.5" in e
               for e in ev)
    # the landing started from -1.8 V and took longer than the old fixed 2 s
    st = s.stats.retained("state")
    y = s.stats.retained("y_v")
    i, j = first_row(s, LANDING), first_row(s, RAMP_DOWN)
    assert y[i] == pytest.approx(-1.8, abs=0.02)
    assert (j - i) * 0.005 > 3.3  # 3.3 V at 1 V/s
    assert abs(y[j] - 1.5) <= 0.05  # the ramp starts from the landed position
    assert s.supervisor.events[-2].reason.startswith("landed") or RAMP_DOWN in st


def test_a_stall_of_more_periods_than_the_row_holds_ends_safe_with_its_count() -> None:
    """The loop stalled for 40,000 periods (200 s; a stopped process, a frozen VM) inside
    one cycle's read: the next row's ``skipped`` saturates at its int16 maximum (it raised
    OverflowError in the control loop before), ``skipped_periods`` keeps the exact count, and
    the run ends safe on what the stall did to the sphere."""
    cfg = with_overrides(Config(), {"telemetry.enabled": False})
    s = build_session(cfg, "virtual", 3.0)
    read = s.device.read
    reads = [0]

    def stalled_read(sample: Any) -> None:
        reads[0] += 1
        if reads[0] == 100:
            s.clock.advance(40_000 * s.loop.period_ns)
        read(sample)

    s.device.read = stalled_read  # type: ignore[method-assign]
    s.run()
    assert s.loop.skipped_periods == 40_000
    assert int(s.stats.retained("skipped").max()) == np.iinfo(np.int16).max
    assert s.supervisor.state == SAFE and s.exit_code == EXIT_FAULT, s.supervisor.fault_reason


def test_skipped_periods_do_not_slow_the_landing_reference() -> None:
    """Every cycle 5 ms late (every other period skipped): the landing reference still moves
    at landing_rate_v_per_s in time, so the allowed time (distance / rate + margin) holds."""
    cfg = with_overrides(Config(), {"telemetry.enabled": False,
                                    "reference.profile": [{"t_s": 0.0, "r_v": 0.0}]})
    s = build_session(cfg, "virtual", None)
    loop, clock, sup = s.loop, s.clock, s.supervisor
    deadline = clock.now_ns()
    loop.start(deadline)
    period = loop.period_ns
    k = 0
    while sup.state != SAFE and k < 2000:
        if k == 200:
            loop.stop_request = "ctl stop command"
        late = period if k >= 200 else 0
        clock.sleep_until(deadline + late)
        loop.cycle(deadline)
        deadline += period + late
        k += 1
    t, r = s.stats.retained("t_s"), s.stats.retained("r_v")
    i = first_row(s, LANDING)
    j = first_row(s, RAMP_DOWN) - 1  # the last landing row (landed within the tolerance)
    assert r[j] > 1.4
    assert (r[j] - r[i]) / (t[j] - t[i]) == pytest.approx(1.0, rel=0.01)  # 1 V/s, in time
    assert any("landed" in e for e in reasons(s)) and s.exit_code == EXIT_OK


def test_second_stop_while_landing_skips_to_the_ramp() -> None:
    cfg = with_overrides(Config(), {"telemetry.enabled": False})
    s = build_session(cfg, "virtual", None)
    loop, clock, sup = s.loop, s.clock, s.supervisor
    deadline = clock.now_ns()
    loop.start(deadline)
    k = 0
    while sup.state != SAFE and k < 2000:
        if k == 300:
            loop.stop_request = "signal SIGTERM"
        if k == 320:
            assert sup.state == LANDING
            loop.stop_request = "signal SIGTERM"
        clock.sleep_until(deadline)
        loop.cycle(deadline)
        deadline += loop.period_ns
        k += 1
    ev = reasons(s)
    assert ev[-2].startswith("landing->ramp_down: stop: signal SIGTERM (second stop while "
                             "landing: ramp now)"), ev
    assert sup.state == SAFE and s.exit_code == EXIT_OK


def test_setpoint_within_the_margin_of_the_envelope_is_refused() -> None:
    cfg = with_overrides(Config(), {"telemetry.enabled": False})
    s = build_session(cfg, "virtual", 1.0)
    s.supervisor.state = RUNNING
    setpoint = _setpoint_fn(s)
    for r_v in (1.99, -1.95, 2.0, 1.61, -1.7):
        why = setpoint(r_v)
        assert why is not None and "safety.setpoint_margin_v = 0.4 V" in why
        assert "[-1.6, 1.6]" in why
    assert setpoint(1.6) is None and s.reference.override_v == 1.6
    s.device.close()


def test_setpoint_at_the_margin_with_the_papers_noise_never_trips_the_envelope() -> None:
    """On the nominal rig, a staircase to +-1.6 V (the default margin of 0.4 V, chosen over
    the mismatch box: docs/robustness.md) in 0.2 V steps with the paper's 0.01 V noise: the
    reading stays well inside the margin."""
    for sign in (1.0, -1.0):
        prof = [{"t_s": float(i), "r_v": sign * min(0.2 * i, 1.6)} for i in range(9)]
        s = run({"reference.profile": prof, "hal.sim.noise_std_v": 0.01, "hal.sim.seed": 1},
                11.0)
        assert s.exit_code == EXIT_OK, reasons(s)
        st = s.stats
        last = (st.retained("state") == RUNNING) & (st.retained("r_v") == sign * 1.6)
        beyond = (st.retained("y_v")[last] - sign * 1.6) * sign
        assert 0.0 < beyond.max() < 0.1  # overshoot plus noise, well inside the margin


# ----------------------------------------------------------------------- degraded solves


class Degrading(PiqpSolver):
    """piqp, really solving every QP; calls in ``bad`` report ``status`` (and with ``late``
    a solve time of 100 ms). Good calls report 0 ns, so a loaded machine never makes one
    late."""

    def __init__(self, bad: range, status: int = SOLVED, late: bool = False) -> None:
        super().__init__()
        self.bad, self.forced, self.late = bad, status, late
        self.calls = 0

    def solve(self) -> int:
        st = super().solve()
        self.calls += 1
        self.solve_ns = 0
        if self.calls in self.bad:
            st = self.status = self.forced
            if self.late:
                self.solve_ns = 100_000_000
        return st


@pytest.mark.parametrize(("status", "late", "reason"), [
    (SOLVED, True, "qp_late"), (FAILED, False, "qp_failed"),
    (MAX_ITER, False, "qp_max_iter"), (INFEASIBLE, False, "qp_failed")],
    ids=["late_but_solved", "failed", "max_iter", "infeasible"])
def test_degraded_solve_applies_the_previous_plan_shifted_then_holds(
        status: int, late: bool, reason: str) -> None:
    # the step to 0.2 V at t = 1 s (cycle 200): a plan with real moves; solves 202..206 bad
    cfg = with_overrides(Config(), {"telemetry.enabled": False})
    s = build_session(cfg, "virtual", 2.0, solver=Degrading(range(202, 207), status, late),
                      enforce_deadlines=late)  # time budgets only where lateness is the case
    ctrl, loop, clock = s.controller, s.loop, s.clock
    deadline = clock.now_ns()
    loop.start(deadline)
    du_col, u_col = s.stats.col["du_cmd_v"], s.stats.col["u_v"]
    for k in range(220):
        clock.sleep_until(deadline)
        loop.cycle(deadline)
        deadline += loop.period_ns
        if k == 200:  # solve 201, applied: the plan in force
            plan = ctrl.plan_v.copy()
        if k == 201:  # the first bad solve: its own answer is not what is applied
            fresh = ctrl.candidate_v.copy()
    assert np.all(np.abs(plan[1:]) > 1e-4), plan  # a plan with real moves to shift
    applied = du_col[201:206]
    np.testing.assert_allclose(applied[:3], np.clip(plan[1:], -0.25, 0.25), atol=1e-12)
    assert applied[3] == 0.0 and applied[4] == 0.0  # plan used up: hold
    if status == SOLVED:  # late but solved: neither its first move nor its second
        assert abs(applied[0] - fresh[0]) > 1e-4 and abs(applied[0] - fresh[1]) > 1e-4
    np.testing.assert_allclose(np.diff(u_col[200:206]), applied, atol=1e-12)
    d = summarise(s)
    assert d["fallbacks"][reason] == 5 and d["qp_paths"]["fallback"] == 5
    assert s.supervisor.state == RUNNING  # 5 < fault_after_misses


# ----------------------------------------------------------------------- backup and windup


def test_backup_controller_takes_over_the_integral_state_at_the_switch() -> None:
    """K 10 % low, eta = 0.1: the integral holds the offset. A solver fault hands the
    landing to the closed-form backup; its first move is what the main MPC would do in
    that state (its z and plan taken over), not the ~0.12 V jump of a backup with z = 0."""
    cfg = with_overrides(Config(), {
        "telemetry.enabled": False, "controller.eta": 0.1, "hal.sim.k_scale": 0.9,
        "estimator.kind": "derivative",  # the integral, not a disturbance state, holds it
        "deadline.fault_after_misses": 1, "reference.profile": [{"t_s": 0.0, "r_v": 0.1}]})
    # a failed status, not a late one: no wall-clock budget (a loaded machine could overrun
    # the compute budget of some earlier cycle, and one miss is a fault here)
    s = build_session(cfg, "virtual", 5.0, solver=Degrading(range(600, 10**6), FAILED))
    s.run()
    assert s.supervisor.fault_reason.startswith("deadline: 1 consecutive")
    assert first_row(s, LANDING) == 600
    i = first_row(s, LANDING)
    st = s.stats
    y, ydot, r, u = (st.retained(k) for k in ("y_v", "ydot_v_per_s", "r_v", "u_v"))
    du_switch = st.retained("du_cmd_v")[i]
    z = s.backup.z  # frozen since the switch (anti-windup: no integration while landing)
    assert abs(z) > 1.0

    def first_move(z_v: float, solver: Any) -> float:
        c = MpcController(s.model, s.controller.settings, solver)
        c.z = z_v
        c.step(float(y[i]), float(ydot[i]), float(u[i - 1]), float(r[i]))
        return c.du_v

    assert du_switch == pytest.approx(first_move(z, make_solver("piqp")), abs=1e-6)
    assert abs(first_move(0.0, None) - du_switch) > 0.1  # what dropping z would have done
    assert s.supervisor.state == SAFE and any("landed" in e for e in reasons(s))


def test_integral_is_frozen_during_fallback_landing_and_ramp_down() -> None:
    cfg = with_overrides(Config(), {"telemetry.enabled": False, "controller.eta": 0.1,
                                    "hal.sim.k_scale": 0.9,
                                    "reference.profile": [{"t_s": 0.0, "r_v": 0.1}]})
    s = build_session(cfg, "virtual", 3.0, solver=Degrading(range(400, 405), FAILED))
    loop, clock, sup, ctrl = s.loop, s.clock, s.supervisor, s.controller
    deadline = clock.now_ns()
    loop.start(deadline)
    z_by_cycle = []
    while sup.state != SAFE:
        clock.sleep_until(deadline)
        loop.cycle(deadline)
        deadline += loop.period_ns
        z_by_cycle.append(ctrl.z)
    z = np.array(z_by_cycle)
    state = s.stats.retained("state")
    assert np.all(np.diff(z[398:404]) == 0.0)  # fallback cycles 399..403
    assert z[397] != z[396]  # ... while it integrates in running
    landing = np.flatnonzero(state >= LANDING)
    assert np.all(z[landing] == z[landing[0] - 1])


def test_anti_windup_saturation_then_release() -> None:
    """tools/anti_windup.py's scenario (README table): slew-limited for many samples, then
    released: conditional integration overshoots less and settles sooner."""
    on, _ = step_response(True)
    off, _ = step_response(False)
    assert on.exit_code == off.exit_code == EXIT_OK
    assert on.held_cycles >= 20 and off.held_cycles >= 20  # really held by the limiter
    assert on.overshoot_v < off.overshoot_v - 0.02
    assert on.settling_s < off.settling_s - 0.1


def test_envelope_counts_both_edges_when_flying_and_only_the_magnet_side_when_capturing() -> None:
    from hal.base import STATUS_OK, Sample
    from maglev_rt.config.schema import SafetyConfig
    from maglev_rt.runtime.supervisor import CAPTURING, RUNNING, Supervisor

    def fault_after(first_y: float, state: int, ys: list[float]) -> str:
        sup, s = Supervisor(SafetyConfig(), 0.005), Sample()
        s.status = STATUS_OK
        for k, y in enumerate([first_y, *ys]):
            sup.tick(k, k * 5_000_000)
            s.y_v = y
            sup.check_sample(s, k * 5_000_000)
            assert k > 0 or sup.state == state
        return sup.fault_reason

    assert fault_after(0.0, RUNNING, [2.5] * 3) == \
        "envelope: y=2.500 V outside [-2.0, 2.0] V for 3 samples"
    assert fault_after(0.0, RUNNING, [-2.5, 2.5, 0.0, 2.5, 2.5]) == ""  # never 3 in a row
    assert fault_after(2.5, CAPTURING, [2.5] * 5) == ""  # below the envelope: on the support
    assert fault_after(2.5, CAPTURING, [-2.5] * 3) == \
        "envelope: y=-2.500 V above the envelope's edge -2.0 V while capturing for 3 samples"
