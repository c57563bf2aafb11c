"""The Python API (maglev_rt.api) and its worked example in docs/api-example.md."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from maglev_rt import api
from maglev_rt.config import Config, ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_simulate_returns_arrays_and_the_summary() -> None:
    run = api.simulate(duration_s=0.5, controller={"rho": 2.0},
                       reference={"profile": [{"t_s": 0.0, "r_v": 0.1}]})
    n = run.summary["cycles"]
    assert run.y_v.shape == (n,) and run["u_v"].shape == (n,) and n > 100
    assert run.summary["final_state"] == "safe" and run.session.cfg.controller.rho == 2.0
    assert set(run.arrays()) == set(run.columns) and "qp_us" in run.columns
    assert run.events[0][1] == "state" and run.events[-1][3] == "safe"
    flying = run.state == api.RUNNING
    assert abs(run.y_v[flying][-1] - 0.1) < 0.01
    with pytest.raises(AttributeError, match="no column"):
        run.nonsense  # noqa: B018


def test_configure_dotted_and_sections_and_errors(tmp_path: Path) -> None:
    cfg = api.configure(None, {"controller.rho": 3.0}, hal={"sim": {"noise_std_v": 0.01}})
    assert cfg.controller.rho == 3.0 and cfg.hal.sim.noise_std_v == 0.01
    p = tmp_path / "c.toml"
    p.write_text("[controller]\nprediction_horizon = 10\n")
    assert api.configure(p).controller.prediction_horizon == 10
    assert api.configure(Config()) == Config()
    with pytest.raises(ConfigError) as e:
        api.configure(controller={"rho": -1.0, "horizn": 3})
    text = str(e.value)
    assert "controller.rho" in text and "controller.horizn" in text  # every problem


def test_docs_example_runs_and_draws_the_paper_figure(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    md = (ROOT / "docs" / "api-example.md").read_text()
    code = re.search(r"```python\n(.*?)```", md, re.S)
    assert code is not None
    lines = [ln for ln in code.group(1).splitlines() if ln.strip()]
    assert len(lines) <= 16  # "a dozen lines" (plus the imports)
    monkeypatch.chdir(tmp_path)
    scope: dict[str, object] = {}
    exec(compile(code.group(1), "docs/api-example.md", "exec"), scope)
    assert (tmp_path / "fig3a.svg").read_text().count("<path") > 4
    # the same curve as the paper reproduction's scenario 5.1-N20-M5
    from tools.paper_scenarios import paper_scenarios, run_scenario

    sc = next(s for s in paper_scenarios(1) if s.id == "5.1-N20-M5")
    _, trace = run_scenario(sc, Config())
    run = api.simulate(duration_s=1.5, controller={"prediction_horizon": 20,
                                                   "control_horizon": 5, "rho": 1.0},
                       estimator={"kind": "oracle"},
                       reference={"profile": [{"t_s": 0.0, "r_v": 0.2}]})
    y = run.y_v[run.state == api.RUNNING]
    k = min(len(y), len(trace.y_v)) - 5
    assert k > 250
    np.testing.assert_allclose(y[:k], trace.y_v[:k], atol=1e-9)
