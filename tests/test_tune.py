"""``maglev-rt tune``: a grid in parallel processes, the table, the snippet, the plot."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from maglev_rt.cli import main
from maglev_rt.config import parse_config
from maglev_rt.services.tune import parse_grid, rank_rows, step_table

ROOT = Path(__file__).resolve().parents[1]


def cfg_file(tmp: Path, extra: str = "") -> Path:
    p = tmp / "cfg.toml"
    p.write_text("[reference]\nprofile = [{t_s = 0.0, r_v = 0.0}, {t_s = 0.3, r_v = 0.2}]\n"
                 + extra)
    return p


def test_tune_2x2x2_grid_on_2_processes_prints_its_table(tmp_path: Path) -> None:
    cfg = cfg_file(tmp_path)
    snip, png = tmp_path / "best.toml", tmp_path / "tune.png"
    p = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "tune", "--config", str(cfg),
                        "--grid", "N=10,20", "M=2,4", "rho=1,10", "--jobs", "2",
                        "--snippet", str(snip), "--plot", str(png)],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    head = next(i for i, ln in enumerate(lines) if "overshoot %" in ln)
    rows = lines[head + 1:head + 9]
    assert [int(r.split()[0]) for r in rows] == list(range(1, 9))
    assert "2 process(es)" in p.stdout and "ranked by Pareto front" in p.stdout
    for col in ("front", "rms mV", "settling s", "rise s", "slew cyc", "u std mV", "max|du| V",
                "QP p99 us", "fault"):
        assert col in lines[head]
    # by front (column 4 of a row: '#', 3 grid values, front), front 1 first
    fronts = [int(r.split()[4]) for r in rows]
    assert fronts == sorted(fronts) and fronts[0] == 1
    assert "[8/8]" in p.stderr  # progress
    best = parse_config(tomllib.loads(snip.read_text()), "best.toml")
    assert f"N={best.controller.prediction_horizon} M={best.controller.control_horizon}" in rows[0]
    assert png.stat().st_size > 10_000


def test_tune_without_a_grid_previews_the_current_config(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = cfg_file(tmp_path, "[controller]\nrho = 3.0\n")
    assert main(["tune", "--config", str(cfg), "--no-plot", "--jobs", "1"]) == 0
    out = capsys.readouterr().out
    assert "current config" in out and "1 combination(s)" in out


def test_tune_over_seeds_and_k_mismatch_reports_the_worst_case(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = cfg_file(tmp_path, "[estimator]\nkind = \"derivative\"\n")  # no disturbance state
    assert main(["tune", "--config", str(cfg), "--grid", "eta=0,0.1", "--seeds", "2",
                 "--noise", "0.005", "--k-scale", "0.9,1.0", "--no-plot", "--jobs", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 combination(s) x 4 run(s)" in out
    rows = [ln for ln in out.splitlines() if ln.strip().startswith(("1 ", "2 "))]
    # with K 10 % low, no integral action never settles at the new level
    assert rows[1].split()[1] == "eta=0" and "never" in rows[1]


def _ranked(out: str) -> list[list[str]]:
    lines = out.splitlines()
    head = next(i for i, ln in enumerate(lines) if "overshoot %" in ln)
    return [ln.split() for ln in lines[head + 1:] if ln.strip()[:1].isdigit()]


def test_tune_does_not_trade_overshoot_for_a_tenth_of_a_millivolt_of_rms(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 25's example on the default profile: N=30 M=4 rho=1 with eta=0.1 (18.6 %
    overshoot, 0.29 s settling) has 0.1 mV less rms than eta=0 (0.18 %, 0.115 s). Ranked by
    rms alone (``--rank rms``, the old default) eta=0.1 wins; the default ranking (Pareto
    front, then the normalised sum) puts eta=0 first. Every row shows the slew-limit cycles
    and the coil voltage's spread at rest. On the settings of the issue (the derivative
    estimator, steps not ramped: the defaults before issue 25)."""
    cfg = tmp_path / "issue25.toml"
    cfg.write_text('[estimator]\nkind = "derivative"\n[reference]\nrate_limit_v_per_s = 0.0\n')
    grid = ["--config", str(cfg), "--grid", "N=30", "M=4", "rho=1",
            "eta=0,0.1", "--no-plot", "--jobs", "2"]
    assert main(["tune", *grid]) == 0
    rows = _ranked(capsys.readouterr().out)
    # '#', N, M, rho, eta, front, rms, overshoot, settling, rise, slew cycles, u std
    by = {r[4]: r for r in rows}
    assert float(by["eta=0.1"][6]) < float(by["eta=0"][6])  # eta=0.1 has the lower rms
    assert float(by["eta=0.1"][7]) > 10.0 > 1.0 > float(by["eta=0"][7])  # overshoot %
    assert [r[4] for r in rows] == ["eta=0", "eta=0.1"]
    assert int(by["eta=0.1"][10]) > int(by["eta=0"][10]) > 0  # cycles at the slew limit
    assert all(float(r[11]) >= 0.0 for r in rows)  # coil voltage std at rest, mV
    assert main(["tune", *grid, "--rank", "rms"]) == 0
    assert [r[4] for r in _ranked(capsys.readouterr().out)] == ["eta=0.1", "eta=0"]


def test_rank_rows_fronts_and_faults() -> None:
    def m(rms: float, os_: float, st: float | None, fault: str = "") -> dict[str, object]:
        return {"rms_error_v": rms, "overshoot_pct": os_,
                "settling_s": math.inf if st is None else st, "fault": fault}
    rows = [({"k": "dominated"}, m(2.0, 5.0, 0.3)), ({"k": "fast"}, m(1.0, 5.0, 0.2)),
            ({"k": "calm"}, m(1.1, 0.1, 0.2)), ({"k": "faulted"}, m(0.1, 0.0, 0.1, "env")),
            ({"k": "never"}, m(0.9, 0.0, None))]
    got = rank_rows(rows, "pareto")
    assert [c["k"] for c, _ in got] == ["calm", "fast", "never", "dominated", "faulted"]
    assert [r["front"] for _, r in got] == [1, 1, 1, 2, 1]
    assert [c["k"] for c, _ in rank_rows(rows, "rms")] == [
        "never", "fast", "calm", "dominated", "faulted"]


def test_tune_reports_a_falling_sphere_as_a_fault_ranked_last(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = cfg_file(tmp_path, "")
    cfg.write_text("[reference]\nprofile = [{t_s = 0.0, r_v = 0.0}, {t_s = 0.2, r_v = 0.9}]\n"
                   "rate_limit_v_per_s = 0.0\n[controller]\nrho = 1.0\n"
                   "[estimator]\nkind = \"oracle\"\n")  # the paper's 5.2: falls without it
    assert main(["tune", "--config", str(cfg), "--grid", "controller.rate_constraint=true,false",
                 "--no-plot", "--jobs", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    last = next(ln for ln in out if ln.strip().startswith("2 "))
    assert "rate_constraint=False" in last and "envelope" in last


@pytest.mark.parametrize("grid,needle", [(["N"], "expected KEY=V1,V2"),
                                         (["N=10", "M=30"], "no combination is a valid"),
                                         (["controller.nope=1"], "no combination is a valid")])
def test_tune_bad_grid_is_exit_2(tmp_path: Path, grid: list[str], needle: str,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tune", "--config", str(cfg_file(tmp_path)), "--grid", *grid,
                 "--no-plot"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_parse_grid_and_step_table() -> None:
    assert parse_grid(["N=10,20", "rho=1,0.5", "controller.model=paper,derived"]) == {
        "controller.prediction_horizon": [10, 20], "controller.rho": [1, 0.5],
        "controller.model": ["paper", "derived"]}
    t = np.arange(100) * 0.01
    r = np.where(t < 0.2, 0.0, 1.0)
    y = np.where(t < 0.2, 0.0, np.minimum(1.1, (t - 0.2) * 5.0))
    y[t >= 0.6] = 1.0
    (s,) = step_table(t, y, r)
    assert s["from_v"] == 0.0 and s["to_v"] == 1.0
    assert abs(s["overshoot_pct"] - 10.0) < 1e-9 and abs(s["settling_s"] - 0.4) < 1e-9
