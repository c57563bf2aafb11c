"""Each claim of the paper's section 5, asserted on a short version of its scenario.

The scenarios run through the daemon in virtual time (tools.paper_scenarios). Where a
claim does not hold under our choices, the test asserts what does hold (REPORT.md says why).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from maglev_rt.config import Config
from tools.paper_scenarios import paper_scenarios, run_scenario

BASE = Config()
SC = {s.id: s for s in paper_scenarios(seeds_54=8)}


def run(sid: str, duration_s: float | None = None, **choices: object):
    sc = SC[sid] if duration_s is None else replace(SC[sid], duration_s=duration_s)
    return run_scenario(sc, BASE, {k.replace("__", "."): v for k, v in choices.items()})


def test_51_n5_diverges_and_overshoot_falls_as_n_grows() -> None:
    assert run("5.1-N5-M5", 0.6)[0]["diverged"]
    overshoot = [run(f"5.1-N{n}-M5", 0.6)[0]["overshoot_pct"] for n in (6, 10, 20, 50)]
    assert all(o is not None for o in overshoot)
    assert overshoot[0] > overshoot[1] > overshoot[2] > overshoot[3]


def test_51_m4_and_m5_are_indistinguishable() -> None:
    _, t4 = run("5.1-N20-M4", 0.6)
    _, t5 = run("5.1-N20-M5", 0.6)
    assert np.max(np.abs(t4.y_v - t5.y_v)) < 0.02 * 0.2  # within 2 % of the step
    _, t1 = run("5.1-N20-M1", 0.6)
    assert np.max(np.abs(t1.y_v - t5.y_v)) > 0.1 * 0.2  # while M = 1 is visibly different


def test_52_rate_constraint_matters_for_large_steps() -> None:
    without, tr = run("5.2-0.85-without", 0.8)
    with_, _ = run("5.2-0.85-with", 0.8)
    # the unconstrained controller asks for a first move the driver cannot make in 5 ms
    assert abs(without["first_du_v"]) > 0.25
    assert np.max(np.abs(tr.u_cmd_v - tr.u_v)) > 0.1  # command vs what could be written
    # and its response is much worse than the rate-constrained one
    assert not without["diverged"] and not with_["diverged"]
    assert without["overshoot_pct"] > 3 * with_["overshoot_pct"]
    # the constrained controller never commands more than 0.25 V per sample
    assert with_["max_abs_du_v"] <= 0.25 + 1e-9
    # at 0.9 V the unconstrained one lets the sphere fall; the constrained one does not
    assert run("5.2-0.9-without", 0.8)[0]["diverged"]
    w90 = run("5.2-0.9-with", 0.8)[0]
    assert not w90["diverged"] and w90["max_abs_du_v"] <= 0.25 + 1e-9


def test_52_depends_on_the_actuator_model_as_reported() -> None:
    """With a per-sample limiter and the applied u fed back, 0.9 V survives (REPORT.md)."""
    m, _ = run("5.2-0.9-without", 0.8, hal__sim__actuator="per-sample-limiter")
    assert not m["diverged"]
    m, _ = run("5.2-0.85-without", 0.8, controller__u_prev_source="command")
    assert m["diverged"]


def test_53_weaker_plant_offset_and_integral_action() -> None:
    none, _ = run("5.3-etanone", 1.2)
    assert none["ss_error_v"] < -0.02 * 0.2  # negative steady-state error
    errs, settle = {}, {}
    for eta in ("0.05", "0.1", "0.2"):
        m, tr = run(f"5.3-eta{eta}", 1.2)
        assert abs(m["ss_error_v"]) < 0.02 * 0.2  # removed
        late = tr.t_s >= 0.3
        errs[eta] = float(np.mean(np.abs(tr.r_v - tr.y_v)[late]))
        settle[eta] = m["settling_s"]
    # "faster for larger eta": by the 2 % settling time only from 0.05 to 0.1 (eta = 0.2
    # overshoots the drop at the start; REPORT.md), by the mean |error| after 0.3 s for all
    assert settle["0.05"] > settle["0.1"]
    assert errs["0.05"] > errs["0.1"] > errs["0.2"]


@pytest.mark.slow
def test_54_noise_degrades_and_larger_rho_helps() -> None:
    clean = run("5.1-N20-M4", 1.0)[0]["rms_error_v"]
    r1 = run("5.4-rho1", 1.0)[0]["rms_error_v"]
    r10 = run("5.4-rho10", 1.0)[0]["rms_error_v"]
    assert r1 > 3 * clean
    assert r10 < r1


@pytest.mark.slow
def test_committed_report_is_what_a_fresh_run_writes(tmp_path) -> None:
    """docs/paper/REPORT.md and metrics.json are tools.reproduce_paper's output at this
    commit (the run's duration in REPORT.md's first line aside; metrics to 1e-9)."""
    import json
    import re
    from pathlib import Path

    from tools.reproduce_paper import main

    paper = Path(__file__).resolve().parents[1] / "docs" / "paper"
    assert main(["--out", str(tmp_path)]) == 0

    def text(p: Path) -> str:
        return re.sub(r"`python -m tools.reproduce_paper` \(\d+ s\)", "(N s)", p.read_text(), count=1)

    assert text(tmp_path / "REPORT.md") == text(paper / "REPORT.md"), \
        "docs/paper/REPORT.md is stale: run python -m tools.reproduce_paper --out docs/paper"

    def close(a: object, b: object, where: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            assert a.keys() == b.keys(), where
            for k in a:
                close(a[k], b[k], f"{where}.{k}")
        elif isinstance(a, list) and isinstance(b, list):
            assert len(a) == len(b), where
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                close(x, y, f"{where}[{i}]")
        elif isinstance(a, float) and isinstance(b, float | int):
            assert abs(a - b) <= 1e-9 * max(1.0, abs(a)), (where, a, b)
        else:
            assert a == b, (where, a, b)

    close(json.loads((tmp_path / "metrics.json").read_text()),
          json.loads((paper / "metrics.json").read_text()), "metrics")
