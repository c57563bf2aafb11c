"""Issue 25: control that holds a mismatched, noisy rig (docs/robustness.md).

The reproductions of the issue, each run through the daemon's own session in virtual time
against the simulated rig, and a fixed subset of the mismatch box of ``tools.robustness``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.config.rules import offset_free_warning, setpoint_range
from maglev_rt.runtime.session import build_session
from maglev_rt.runtime.supervisor import RUNNING, SAFE
from tools import robustness

pytestmark = pytest.mark.slow


def run(overrides: dict[str, Any], duration_s: float) -> Any:
    cfg = with_overrides(Config(), {"telemetry.enabled": False, **overrides})
    s = build_session(cfg, "virtual", duration_s)
    s.run()
    return s


def reasons(s: Any) -> list[str]:
    return [e.reason for e in s.supervisor.events]


def landed(s: Any) -> bool:
    return s.supervisor.state == SAFE and any(r.startswith("landed at") for r in reasons(s))


def test_kalman_with_a_10_percent_weak_magnet_lands_without_fault_and_offset() -> None:
    """Issue 25, first run: `k_scale = 0.9` with the Kalman filter (now with its
    disturbance state by default) ends landed, without a fault, and tracks 0.2 V without
    offset (it was 0.6 V off, and the landing left the envelope)."""
    s = run({"hal.sim.k_scale": 0.9, "estimator.kind": "kalman"}, 10.0)
    assert s.supervisor.fault_reason == "" and landed(s)
    st = s.stats
    t, y, r = st.retained("t_s"), st.retained("y_v"), st.retained("r_v")
    hold = (st.retained("state") == RUNNING) & (t > 3.0) & (t < 4.0)  # r = 0.2 V since 1 s
    assert np.all(r[hold] == 0.2)
    assert abs(float(np.mean(y[hold])) - 0.2) < 1e-3
    assert abs(float(np.mean(st.retained("ydot_v_per_s")[hold]))) < 0.05  # was -7.2 V/s


def test_no_integral_action_with_a_10_percent_weak_magnet_lands_on_a_stop() -> None:
    """Issue 25, second run: `eta = 0` (no disturbance state: the paper's derivative) and K
    10 % off: the stop lands (it timed out at y = 1.739 V, the ramp below the landing point),
    and check-config says the configuration is not offset-free, naming the fix."""
    ov = {"hal.sim.k_scale": 0.9, "estimator.kind": "derivative", "controller.eta": 0.0}
    s = run(ov, 3.0)
    assert s.supervisor.fault_reason == "" and landed(s)
    assert not any("timeout" in r for r in reasons(s))
    why = offset_free_warning(with_overrides(Config(), ov))
    assert why is not None and "estimator.disturbance = true" in why and "eta" in why
    assert offset_free_warning(Config()) is None


def test_the_default_profile_with_the_papers_noise_is_quiet() -> None:
    """Issue 25, third run: the default configuration with 0.01 V of sensor noise: under 1 %
    of the cycles at the slew limit (was 159 of 2,000) and a coil voltage spread at rest
    under 40 mV (was 106 mV); no fault, landed."""
    s = run({"hal.sim.noise_std_v": 0.01}, 10.0)
    assert s.supervisor.fault_reason == "" and landed(s)
    st = s.stats
    on = st.retained("state") == RUNNING
    slew = np.abs(st.retained("du_v")[on]) >= 0.25 - 1e-9
    assert slew.mean() < 0.01
    t = st.retained("t_s")[on]
    rest = t >= t[-1] - 2.0  # r = 0 V since 7 s
    assert float(np.std(st.retained("u_v")[on][rest])) < 0.040


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_step_to_the_lowest_setpoint_with_noise_stays_in_the_envelope(seed: int) -> None:
    """Issue 25: one step 0 -> -1.9 V at 0.01 V noise faulted in 2 of 3 seeds. -1.9 V is now
    refused (the margin is 0.4 V); the lowest setpoint accepted, -1.6 V, on a K 10 % strong
    rig (which faulted 4 of 4 before), does not trip the envelope and lands."""
    cfg = with_overrides(Config(), {"telemetry.enabled": False})
    lo, hi = setpoint_range(cfg)
    assert lo == pytest.approx(-1.6) and hi == pytest.approx(1.6)
    s = run({"hal.sim.noise_std_v": 0.01, "hal.sim.seed": seed, "hal.sim.k_scale": 1.1,
             "reference.profile": [{"t_s": 0.0, "r_v": 0.0}, {"t_s": 0.5, "r_v": lo}]}, 2.5)
    assert s.supervisor.fault_reason == "" and landed(s)


def test_a_10_percent_weak_magnet_steps_to_the_highest_setpoint() -> None:
    """Issue 25: with K 10 % weak, steps to 1.7, 1.8 or 1.9 V fell, 12 of 12. The highest
    setpoint accepted (1.6 V), with noise: held, no fault, landed."""
    hi = setpoint_range(Config())[1]
    for seed in (0, 1):
        s = run({"hal.sim.noise_std_v": 0.01, "hal.sim.seed": seed, "hal.sim.k_scale": 0.9,
                 "reference.profile": [{"t_s": 0.0, "r_v": 0.0}, {"t_s": 0.5, "r_v": hi}]},
                2.5)
        assert s.supervisor.fault_reason == "" and landed(s)


CORNERS = [  # (K, i0, sensor gain, offset, noise, delay in periods): a fixed subset
    (1.1, 1.1, 1.05, 0.1, 0.02, 1.0),
    (0.9, 1.1, 0.95, -0.1, 0.02, 1.0),
    (1.2, 0.9, 0.95, -0.1, 0.0, 0.0),
    (1.0, 1.0, 1.0, 0.0, 0.01, 0.5),
]


@pytest.mark.parametrize("corner", CORNERS, ids=[str(c) for c in CORNERS])
def test_the_default_holds_and_lands_over_a_subset_of_the_box(
        corner: tuple[float, ...]) -> None:
    """`tools.robustness` on a fixed subset of the box: every scenario (capture from the
    support, then the default profile or a step to an edge of the setpoint range, then a
    stop) without a fault, landed."""
    base = Config()
    keys = list(robustness.BOX)
    point = dict(zip(keys, corner, strict=True))
    point["hal.sim.input_delay_s"] *= base.loop.period_s
    for name in robustness.SCENARIOS:
        cfg = robustness.scenario_config(base, name, point, seed=0)
        m = robustness.run_one(cfg, robustness.duration_s(cfg))
        assert m["can_lift"] and not robustness.failed(m), (name, m)
        assert m["captured"]


def test_where_the_sphere_cannot_be_lifted_the_capture_faults_and_held_starts_are_flown() -> None:
    """K 20 % weak, i0 10 % low: no 5 V lifts the sphere from the support, so the capture
    faults (the box's "cannot lift" row). With ``--held`` the point is flown from 0 V on the
    plant's own equilibrium input, and what that shows is reported, not hidden: the
    disturbance state starts at 0, the loop's first moves drop the input by about 1 V toward
    the model's equilibrium, and the sphere falls out of the envelope (docs/robustness.md)."""
    base = Config()
    point = dict(zip(robustness.BOX, (0.8, 0.9, 1.0, 0.0, 0.0, 0.0), strict=True))
    cfg = robustness.scenario_config(base, "profile", point, seed=0)
    m = robustness.run_one(cfg, robustness.duration_s(cfg))
    assert not m["can_lift"] and m["fault"].startswith("capture") and not robustness.failed(m)
    cfg = robustness.scenario_config(base, "profile", point, seed=0, held=True)
    assert cfg.hal.sim.start_input == "plant" and cfg.hal.sim.initial_y_v == 0.0
    m = robustness.run_one(cfg, robustness.duration_s(cfg))
    assert m["held"] and m["fault"].startswith("envelope") and robustness.failed(m)
    rows = robustness.table([("profile", point, m)])
    assert [r["scenario"] for r in rows] == ["profile, held at 0 V where it cannot lift"]
