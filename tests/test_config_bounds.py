"""Every legal configuration is bounded: each numeric key at its extremes either is refused
by the configuration's checks (``check-config`` exits 2) or gives a short virtual run that
finishes within a time and memory budget, never a traceback.

The extremes of a key are enumerated, not drawn at random (the test's run time is fixed):
each bound of the key (its ``ge``/``gt``/``le``/``lt`` and the cross-key bounds of
:data:`maglev_rt.config.rules.SCALED_BOUNDS` at the base configuration), one step inside
and one step outside it (the next float, or +-1 for an integer), and, on a side without a
bound, a huge value (+-1e12) and 0. Every other key keeps its value in the base: each of
:data:`BASES` in turn (the defaults, and two that put the other models, estimators,
predictions and reference kinds to use).

Budget: each run is ``api.simulate(duration_s=0.2)`` (what ``maglev-rt run --clock virtual
--duration 0.2`` runs), in one worker process under ``RLIMIT_AS`` = 1 GiB, each run at most
:data:`RUN_BUDGET_S` of wall time (SIGALRM) and the whole sweep at most
:data:`SWEEP_BUDGET_S` (a run that does not even serve its alarm is named by the last
case the worker started).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.config.load import _hints, _is_schema
from maglev_rt.config.rules import SCALED_BOUNDS
from maglev_rt.config.schema import _spec

RUN_BUDGET_S = 20.0
SWEEP_BUDGET_S = 90.0
MEMORY_BUDGET_B = 1 << 30
HUGE = 1e12
BASES: tuple[dict[str, Any], ...] = (
    {},
    {"controller.model": "derived", "estimator.kind": "kalman", "estimator.disturbance": True,
     "controller.eta": 0.5, "reference.kind": "chirp"},
    {"controller.model": "scheduled", "controller.prediction": "plain",
     "reference.kind": "prbs", "reference.repeat": True, "hal.sim.noise_std_v": 0.01},
)
ROOT = Path(__file__).resolve().parent.parent


def numeric_keys(cls: type = Config, prefix: str = "") -> Iterator[tuple[str, type, Any]]:
    """``(dotted path, int or float, KeySpec)`` of every scalar numeric key."""
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if _is_schema(tp):
            yield from numeric_keys(tp, f"{prefix}{f.name}.")
        elif tp in (int, float):
            yield f"{prefix}{f.name}", tp, _spec(f)


def _around(tp: type, b: float) -> list[float]:
    if tp is int:
        return [math.floor(b) - 1, math.floor(b), math.ceil(b), math.ceil(b) + 1]
    return [math.nextafter(b, -math.inf), b, math.nextafter(b, math.inf)]


def extremes(tp: type, spec: Any, scaled: list[float]) -> list[float]:
    """The values a key is driven to (see the module docstring)."""
    lo = spec.ge if spec.ge is not None else spec.gt
    hi = spec.le if spec.le is not None else spec.lt
    out = [v for b in (lo, hi, *scaled) if b is not None for v in _around(tp, b)]
    out += [] if lo is not None else [-HUGE, 0.0]
    out += [] if hi is not None else [HUGE]
    return sorted({int(v) if tp is int else float(v) for v in out
                   if tp is float or abs(v) < 2 ** 63})


def cases(base: dict[str, Any]) -> list[dict[str, Any]]:
    cfg = with_overrides(Config(), base)
    scaled: dict[str, list[float]] = {}
    for path, _op, bound, *_ in SCALED_BOUNDS:
        if math.isfinite(b := bound(cfg)):
            scaled.setdefault(path, []).append(b)
    return [{**base, path: v} for path, tp, spec in numeric_keys()
            for v in extremes(tp, spec, scaled.get(path, []))]


def _worker() -> None:  # pragma: no cover - runs in the subprocess
    """Read the cases (JSON) from stdin; for each print ``start`` and then its outcome."""
    import resource
    import signal
    import time
    import traceback

    from maglev_rt import api
    from maglev_rt.config import ConfigError

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_BUDGET_B, MEMORY_BUDGET_B))

    def over(signum: int, frame: Any) -> None:
        raise TimeoutError(f"over the run budget of {RUN_BUDGET_S} s")

    signal.signal(signal.SIGALRM, over)
    for i, case in enumerate(json.load(sys.stdin)):
        print(json.dumps({"start": i}), flush=True)
        t0 = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, RUN_BUDGET_S)
        try:
            try:
                cfg = api.configure(overrides=case)
            except ConfigError:
                out: dict[str, Any] = {"refused": True}
            else:
                run = api.simulate(cfg, duration_s=0.2)
                out = {"exit": run.session.exit_code}
        except BaseException:  # every failure is reported, with its traceback
            out = {"error": traceback.format_exc(limit=-3)}
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        out.update(i=i, s=round(time.perf_counter() - t0, 3))
        print(json.dumps(out), flush=True)


def test_the_extremes_cover_every_bound_and_the_unbounded_sides() -> None:
    spec = dict((p, s) for p, _, s in numeric_keys())
    assert extremes(int, spec["controller.prediction_horizon"], []) == [0, 1, 2, 199, 200, 201]
    assert extremes(float, spec["rig.y0_v"], []) == [-HUGE, 0.0, HUGE]
    assert 5e-324 in extremes(float, spec["rig.m_kg"], [])  # just above gt = 0


def test_every_numeric_key_at_its_extremes_is_refused_or_runs_within_the_budget() -> None:
    todo = [c for base in BASES for c in cases(base)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get(
        "PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", "from tests.test_config_bounds import "
                             "_worker; _worker()"], cwd=ROOT, env=env, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        out, _ = proc.communicate(json.dumps(todo), timeout=SWEEP_BUDGET_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    lines = [json.loads(x) for x in out.splitlines()]
    results = {r["i"]: r for r in lines if "i" in r}
    started = [r["start"] for r in lines if "start" in r]
    hung = [todo[i] for i in started if i not in results]
    assert not hung, f"over the sweep budget of {SWEEP_BUDGET_S} s in {hung}"
    bad = [(todo[i], r) for i, r in results.items()
           if "error" in r or r["s"] > RUN_BUDGET_S or r.get("exit") == 1]
    assert not bad, "\n".join(f"{c}: {r}" for c, r in bad)
    assert len(results) == len(todo)
    ran = sum("exit" in r for r in results.values())
    assert ran > len(todo) // 4, "most extremes refused: the sweep tests little"


@pytest.mark.parametrize(("text", "key"), [
    ("[hal.sim]\nmax_step_s = 1e-12\n", "hal.sim.max_step_s"),
    ("[controller]\nmodel = \"scheduled\"\nschedule_spacing_v = 1e-4\n",
     "controller.schedule_spacing_v"),
    ("[safety]\nstuck_samples = 100000000\n", "safety.stuck_samples"),
    ("[rig]\nslew_v_per_s = 1e-9\n", "rig.slew_v_per_s"),
    ("[hal]\nbackend = \"serial\"\n[hal.serial]\nrig_watchdog_s = 100\n",
     "hal.serial.rig_watchdog_s"),
    ("[control]\nsocket_path = \"/tmp\"\n", "control.socket_path"),
    ("[controller]\nprediction = \"plain\"\nprediction_horizon = 150\n",
     "controller.prediction_horizon")])
def test_the_configs_refused_only_by_run_are_refused_by_check_config(
        tmp_path: Path, text: str, key: str) -> None:
    """What ran out of time or memory, or was refused only by ``run`` (issue 30): exit 2
    from ``check-config``, the key named."""
    (f := tmp_path / "c.toml").write_text(text)
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "check-config", str(f)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"{key} = " in r.stderr, r.stderr


def test_a_chirp_of_a_million_seconds_runs_in_little_memory(tmp_path: Path) -> None:
    """The excitation is computed per cycle: ``duration_s = 1e6`` (22 GB when it was sampled
    ahead) runs under a 1 GiB address-space limit."""
    (f := tmp_path / "c.toml").write_text("[reference]\nkind = \"chirp\"\nduration_s = 1e6\n"
                                          "start_s = 0.0\n[telemetry]\nenabled = false\n")
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30));"
            " from maglev_rt.cli import main; sys.exit(main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, "run", "--config", str(f), "--clock",
                        "virtual", "--duration", "2"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]


def test_the_ring_bound_is_the_statistics_window() -> None:
    from maglev_rt.config.schema import TelemetryConfig
    from maglev_rt.runtime.stats import MAX_WINDOW_ROWS

    f = next(f for f in dataclasses.fields(TelemetryConfig) if f.name == "ring_capacity")
    assert _spec(f).le == MAX_WINDOW_ROWS - 1
