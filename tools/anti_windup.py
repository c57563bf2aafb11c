"""Saturation then release, with and without the integral anti-windup (README "Anti-windup").

``python -m tools.anti_windup`` runs one scenario twice in virtual time and prints a
markdown table: the MPC with integral action (``eta``), a coil driver slower than the
paper's (``rig.slew_v_per_s``) so that a setpoint step holds the input at the slew limit
for many samples, then releases it. Without anti-windup ``z`` integrates the large error
of the slew-limited stretch and overshoots; with conditional integration it does not.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.session import Session, build_session, summarise
from maglev_rt.runtime.supervisor import RUNNING
from tools import md_table

#: The scenario: eta = 0.3, a 10 V/s driver, a 0.3 V step at 1 s.
SCENARIO = {"controller.eta": 0.3, "rig.slew_v_per_s": 10.0, "telemetry.enabled": False,
            # the integral is the subject: the paper's rho and derivative, no disturbance state
            "controller.rho": 1.0, "estimator.kind": "derivative",
            "reference.profile": [{"t_s": 0.0, "r_v": 0.0}, {"t_s": 1.0, "r_v": 0.3}]}
STEP_T_S = 1.0
STEP_V = 0.3
BAND_V = 0.01  # settled: within this of the setpoint from then on


@dataclass(frozen=True)
class StepResult:
    """Overshoot (V, beyond the setpoint), settling time (s after the step, into
    ``BAND_V``), cycles with the input held by the limiter after the step, exit code."""

    anti_windup: bool
    overshoot_v: float
    settling_s: float
    held_cycles: int
    exit_code: int


def step_response(anti_windup: bool, duration_s: float = 4.0) -> tuple[StepResult, Session]:
    """Run the scenario once in virtual time."""
    cfg = with_overrides(Config(), {**SCENARIO, "controller.anti_windup": anti_windup})
    s = build_session(cfg, "virtual", duration_s)
    s.run()
    st = s.stats
    t, y, u = st.retained("t_s"), st.retained("y_v"), st.retained("u_v")
    k = (t >= STEP_T_S) & (st.retained("state") == RUNNING)
    e = y[k] - STEP_V
    out = np.flatnonzero(np.abs(e) > BAND_V)
    settling = float(t[k][out[-1] + 1] - STEP_T_S) if out.size else 0.0
    du_max = cfg.rig.slew_v_per_s * cfg.loop.period_s
    held = int(np.sum(np.abs(np.diff(u[k])) >= du_max * (1 - 1e-9)))
    assert summarise(s)["final_state"] == "safe"
    return StepResult(anti_windup, float(np.max(e)), settling, held, s.exit_code), s


def main(argv: list[str] | None = None) -> int:
    """Print the comparison table."""
    argparse.ArgumentParser(prog="python -m tools.anti_windup", description=__doc__).parse_args(
        argv)
    runs = [step_response(aw)[0] for aw in (True, False)]
    print("\n".join(md_table(
        ["anti_windup", "overshoot (V)", "settling to 0.01 V (s)", "cycles at the slew limit"],
        ([str(r.anti_windup).lower(), f"{r.overshoot_v:.3f}", f"{r.settling_s:.3f}",
          r.held_cycles] for r in runs))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
