"""Benchmark harness: ``python -m tools.bench [--quick] [--json PATH] [--out BENCHMARKS.md]
[--only PART ...]`` (progress on stderr).

Every comparison runs its alternatives in this process (cyclictest as a child), interleaved
in rounds. The parts: ``qp`` (:mod:`tools.qp_sequence`'s QPs through every solver of
:mod:`tools.bench_solvers`, against :mod:`tools.bench_exact`'s certified optimum),
``scaling`` (the controller over an (N, M) grid, here), ``loop`` and ``misc``
(:mod:`tools.bench_loop`); :mod:`tools.bench_report` judges the targets and renders.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import importlib.metadata
import json
import math
import os
import platform
import pstats
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from maglev_rt.config import Config, with_overrides
from maglev_rt.control.mpc import MpcController
from maglev_rt.control.qp import PATH_NAMES, SOLVED, DaqpSolver, WarmStartSolver
from maglev_rt.runtime.session import build_session
from maglev_rt.services.tune_host import tune_host
from tools import bench_loop, bench_solvers, qp_sequence
from tools.bench_report import before_summary, evaluate_targets, keep_analysis, render_markdown
from tools.bench_solvers import FloatArray, make, references, rotated, timed, us_stats


@dataclass(frozen=True)
class Plan:
    """How much of everything one run measures."""

    name: str
    record_s: float  # per recording run (4 runs at 200 Hz)
    qp_rounds: int
    loop_rounds: int
    loop_s: dict[int, dict[str, float]]  # rate -> alternative -> total seconds
    scaling: tuple[tuple[int, int], ...]
    scaling_s: float
    scaling_rounds: int
    b2b_s: dict[int, float]
    alloc: tuple[int, int]  # warm-up cycles, traced cycles
    profile: bool = True
    solvers: tuple[str, ...] = tuple(bench_solvers.SOLVERS)
    #: ``maglev-rt tune-host`` at 200 Hz first (s per candidate per round, rounds; 0: not
    #: run): its choice runs as the loop alternative ``tuned`` at every rate
    tune: tuple[float, int] = (0.0, 0)


_GRID = tuple((n, m) for n in (10, 20, 50, 100, 200) for m in (2, 4, 10))
#: Not run at N = 200 (a step takes 20-200 ms there, and both fail from N = 10 on).
_SLOW = ("osqp", "cvxpy")
_ALL = [key for key, _kind, _opt in bench_loop.ALTERNATIVES]

FULL = Plan("full", 13.0, 3, 4,
            {200: dict.fromkeys(_ALL, 20.0),
             1000: dict.fromkeys(_ALL, 20.0) | {"cyclictest": 60.0, "sleep-spin": 60.0}},
            _GRID, 3.0, 2, {200: 60.0, 1000: 20.0}, (40000, 5000), tune=(5.0, 3))
QUICK = Plan("quick", 2.6, 2, 2,
             {200: dict.fromkeys(_ALL, 2.0),
              1000: dict.fromkeys(_ALL, 2.0) | {"cyclictest": 4.0, "sleep-spin": 4.0}},
             _GRID, 0.9, 1, {200: 10.0, 1000: 4.0}, (2000, 1000), tune=(1.5, 2))
#: For tests: a few hundred QPs, ~1 s loops.
TINY = Plan("tiny", 0.3, 2, 1,
            {200: {"cyclictest": 1.0, "sleep-spin": 1.0},
             1000: {"cyclictest": 1.0, "sleep-spin": 1.0}},
            ((10, 2), (20, 4)), 0.5, 1, {200: 2.0, 1000: 1.0}, (300, 200), profile=False,
            tune=(0.25, 1))


class Progress:
    """Elapsed time and a label per step, on stderr (given a ``total``, the step's number)."""

    def __init__(self, quiet: bool = False, total: int = 0) -> None:
        self.t0 = time.perf_counter()
        self.quiet, self.total, self.done = quiet, total, 0

    def __call__(self, label: str) -> None:
        self.done += 1
        if not self.quiet:
            n = f"{self.done}/{self.total} " if self.total else ""
            sys.stderr.write(f"[{time.perf_counter() - self.t0:7.1f} s] {n}{label}\n")
            sys.stderr.flush()


def _version(pkg: str) -> str | None:
    try:
        return importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine_info() -> dict[str, Any]:
    """CPU, cores, kernel, Python, library versions, load, privileges."""
    cpu = platform.processor() or ""
    hyper = None
    try:
        cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text()
                    .splitlines() if ln.startswith("model name")), cpu)
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        hyper = next((ln.split(":", 1)[1].strip() for ln in out.splitlines()
                      if ln.startswith("Hypervisor vendor")), None)
    except (OSError, subprocess.SubprocessError):
        pass
    ct = bench_loop.cyclictest_available()
    ct_version = None
    if ct:
        with_help = subprocess.run([ct, "--help"], capture_output=True, text=True, timeout=10)
        first = (with_help.stdout or with_help.stderr).splitlines()
        ct_version = next((ln.strip() for ln in first if "cyclictest V" in ln), None)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    return {"cpu": cpu, "cores": os.cpu_count(), "hypervisor": hyper,
            "kernel": f"{platform.system()} {platform.release()} {platform.version()}",
            "python": platform.python_version(), "root": os.geteuid() == 0,
            "loadavg_start": list(os.getloadavg()), "cyclictest": ct_version,
            "git_commit": commit or None,
            "versions": {p: _version(p) for p in ("numpy", "piqp", "daqp", "osqp", "quadprog",
                                                  "cvxpy", "scipy", "proxsuite",
                                                  "cmeel-qpoases", "rerun-sdk")},
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "shared": "a shared 2-core virtual machine: other jobs ran during the benchmark"}


def _profile(fn: Callable[[], Any], top: int = 12) -> list[dict[str, Any]]:
    """cProfile of ``fn``: the ``top`` functions by own time (share, calls, us per call)."""
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values())  # type: ignore[attr-defined]
    rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:top]  # type: ignore[attr-defined]
    out = []
    for (file, line, func), (_cc, nc, tt, _ct, _callers) in rows:
        where = f"{Path(file).name}:{line}({func})" if line else func
        out.append({"function": where, "share": tt / total if total else 0.0, "calls": nc,
                    "own_us_per_call": tt / nc * 1e6 if nc else 0.0})
    return out


def _active_counts(data: Any, log: list[Any], ref: np.ndarray, m_ctrl: int) -> dict[str, int]:
    """QPs of the sequence in which each kind of constraint is active at the optimum."""
    act = dict.fromkeys(("rate", "input", "output", "slack>0", "any"), 0)
    for (_f, lo, hi), x in zip(log, ref, strict=True):
        gx = data.g @ x
        near = (np.abs(gx - lo) < 1e-9) | (np.abs(gx - hi) < 1e-9)
        hit = {"rate": bool(np.any(np.abs(np.abs(x[:m_ctrl]) - data.xu[0]) < 1e-9)),
               "input": bool(np.any(near[:m_ctrl])), "output": bool(np.any(near[m_ctrl:])),
               "slack>0": bool(x[-1] > 1e-9)}
        hit["any"] = hit["rate"] or hit["input"] or hit["output"]
        for k, v in hit.items():
            act[k] += v
    return act


def _cache_warm(data: Any, log: list[Any], rounds: int,
                daqp_us: list[np.ndarray]) -> dict[str, Any]:
    """maglev_rt over the sequence a second time with the same solver (its factor cache has
    met the sequence's active sets once: what a daemon that has run a while sees), untimed
    first pass, timed second; next to daqp's times of the same rounds."""
    r = bench_solvers.replay(["maglev_rt"], data, log, rounds, warm_passes=1)["maglev_rt"]
    assert r.paths is not None
    ours, dq = us_stats(np.concatenate(r.times_us)), us_stats(np.concatenate(daqp_us[:rounds]))
    return ours | {"p99_ratio_to_daqp": ours["p99_us"] / dq["p99_us"],
                   "median_ratio_to_daqp": ours["median_us"] / dq["median_us"],
                   "paths": {PATH_NAMES[p]: int(np.sum(r.paths == p)) for p in PATH_NAMES
                             if np.any(r.paths == p)}}


#: The peers issue 28's table sets beside maglev_rt: qpOASES's hot start, daqp, proxsuite.
PEERS = ("qpoases", "daqp", "proxsuite")


def peer_table(summ: dict[str, dict[str, Any]], skipped: dict[str, str]) -> dict[str, Any]:
    """Each of :data:`PEERS` against maglev_rt on the same rounds: its median and p99 over
    maglev_rt's, its max error and failed solves, or why it was skipped."""
    o = summ["maglev_rt"]
    return {n: {"median_ratio": summ[n]["median_us"] / o["median_us"],
                "p99_ratio": summ[n]["p99_us"] / o["p99_us"]}
            | {k: summ[n][k] for k in ("median_us", "p99_us", "max_err", "failures", "note")}
            if n in summ else {"skipped": skipped.get(n, "not in the run's solvers")}
            for n in PEERS}


def run_qp(plan: Plan, progress: Progress) -> dict[str, Any]:
    """Item 1: the recorded sequence through every solver; accuracy against the exact optimum."""
    names, skipped = bench_solvers.available(plan.solvers)
    progress("recording the QP sequence (closed loop, virtual time)")
    data, log = qp_sequence.record_sequence(plan.record_s)
    res = bench_solvers.replay(names, data, log, plan.qp_rounds, progress)
    hints = {k: res[k].xs for k in ("quadprog", "piqp") if k in res}
    ref, unverified = references(data, log, hints, progress)  # type: ignore[arg-type]
    summ = bench_solvers.summary(res)
    for name, r in res.items():
        assert r.xs is not None and r.status is not None
        err, viol, fails = bench_solvers.accuracy(data, log, r.xs, r.status, ref)
        summ[name].update({"max_err": err, "max_violation": viol, "failures": fails})
    out: dict[str, Any] = {"qp": summ, "skipped_solvers": skipped}
    if "maglev_rt" in summ:
        out["qp_peers"] = peer_table(summ, skipped)
    m_ctrl = int(np.sum(np.isfinite(data.xu)))
    out["qp_sequence"] = {
        "qps": len(log), "recorded_with": qp_sequence.RECORDED_WITH, "rounds": plan.qp_rounds,
        "unverified_references": unverified,
        "active": _active_counts(data, log, ref, m_ctrl),
        "n_variables": data.n, "n_rows": data.m}
    ours = res.get("maglev_rt")
    if ours is not None and ours.paths is not None:
        t, paths = ours.times_us[0], ours.paths
        out["qp_sequence"]["maglev_rt_paths"] = {
            PATH_NAMES[p]: {"count": int(np.sum(paths == p))} | us_stats(t[paths == p])
            for p in PATH_NAMES if np.any(paths == p)}
    if "maglev_rt" in names and "daqp" in res:
        progress("maglev_rt's QP with its factor cache warm (a second pass)")
        out["qp_sequence"]["maglev_rt_cache_warm"] = _cache_warm(
            data, log, plan.qp_rounds, res["daqp"].times_us)
    if plan.profile and "maglev_rt" in names:
        progress("profiling maglev_rt's QP over the sequence (cProfile)")
        d = qp_sequence.fresh(data)
        solver = make("maglev_rt")
        solver.setup(d)

        def again() -> None:
            for rec in log:
                qp_sequence.load(d, rec)
                solver.solve()

        out["profiles"] = {"qp_maglev_rt": _profile(again)}
    return out


def _plain_cond(ctrl: MpcController) -> float:
    """cond of the QP Hessian the plain formulation would have (moves, and the slack's
    1e-2 when the output limits are soft), from the controller's plain ``P``."""
    m = ctrl.settings.control_horizon
    h = ctrl.p_a.T @ ctrl.p_a + ctrl.settings.rho * np.eye(m)
    if ctrl.soft:
        h = np.block([[h, np.zeros((m, 1))], [np.zeros((1, m)), np.full((1, 1), 1e-2)]])
    return float(np.linalg.cond(h))


#: The scaling study's extra row: the daemon's solver on the plain formulation
#: (``controller.prediction = "plain"``, the moves as the QP's variables).
PLAIN = "maglev_rt_plain"


def scaling_point(n_pred: int, n_ctrl: int, names: Sequence[str], seconds: float, rounds: int,
                  progress: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """Controller step time and accuracy per solver at horizon ``N``, control horizon ``M``.

    A closed-loop virtual-time run (200 Hz, 0.85 V steps and reversals, 0.01 V noise,
    recorded with the warm start around daqp) gives the controller's inputs; each solver's
    controller (the daemon's default, conditioned formulation; plus :data:`PLAIN`, the
    daemon's solver on the plain one) then replays them in order, rounds interleaved. The
    moves and slack each applies are compared, in volts, with those of the certified
    optimum of the conditioned QP (a change of variables of the same problem, whose
    doubles keep the optimum at every N; the plain QP's do not beyond N ~ 50).
    """
    ov = qp_sequence.run_overrides(0.01, 0.9, (-3.0, 5.0), qp_sequence.PROFILE, 0)
    ov.update({"controller.prediction_horizon": n_pred, "controller.control_horizon": n_ctrl})
    cfg = with_overrides(Config(), ov)
    rec = qp_sequence.Recorder(WarmStartSolver(DaqpSolver()))
    s = build_session(cfg, "virtual", seconds, solver=rec)
    inputs: list[tuple[float, ...]] = []
    xis: list[FloatArray] = []
    ctrl = s.controller
    assert isinstance(ctrl, MpcController), "the scaling study runs one (unscheduled) model"
    step = ctrl.step

    def spy(*args: float) -> int:
        inputs.append(args)
        status = step(*args)
        xis.append(ctrl._xi.copy())
        return status

    ctrl.step = spy  # type: ignore[method-assign, assignment]
    s.run()
    log = rec.log
    all_names = [*names, PLAIN] if "maglev_rt" in names else list(names)
    plain_settings = dataclasses.replace(ctrl.settings, prediction="plain")
    point: dict[str, Any] = {"N": n_pred, "M": n_ctrl, "qps": len(log),
                             "cond_H": float(np.linalg.cond(ctrl.qp.h)),
                             "cond_H_plain": _plain_cond(ctrl),
                             "prediction": ctrl.settings.prediction}
    setup_failed: dict[str, str] = {}
    first: dict[str, list[tuple[FloatArray, FloatArray, int]]] = {}  # moves+slack, x, status
    times: dict[str, list[float]] = {n: [] for n in all_names}
    for r in range(rounds):
        for name in rotated(all_names, r):
            progress(f"scaling N={n_pred} M={n_ctrl} round {r + 1}: {name}")
            try:
                with bench_solvers.quiet_stdout():
                    c = (MpcController(s.model, plain_settings, make("maglev_rt"))
                         if name == PLAIN else MpcController(s.model, ctrl.settings, make(name)))
            except (ValueError, ArithmeticError) as e:  # e.g. the plain H singular in doubles
                setup_failed[name] = f"setup failed: {type(e).__name__}: {e}"
                continue
            solver = c.solver
            assert solver is not None
            with timed():
                for args in inputs:
                    t0 = time.perf_counter_ns()
                    status = c.step(*args)
                    times[name].append((time.perf_counter_ns() - t0) * 1e-3)
                    if r == 0:
                        first.setdefault(name, []).append(
                            (np.append(c.candidate_v, c.slack_v), solver.x.copy(), status))
    moves, xs, st = ({k: np.array([row[j] for row in v]) for k, v in first.items()}
                     for j in range(3))
    progress(f"scaling N={n_pred} M={n_ctrl}: exact reference")
    ref, unverified = references(ctrl.qp, log, {k: v for k, v in xs.items()
                                                if k in ("piqp", "quadprog")})
    point["unverified_references"] = unverified
    ref_moves = np.array([np.append(ctrl._l @ x[:n_ctrl] + ctrl._lx @ xi,
                                    x[-1] if ctrl.soft else 0.0)
                          for x, xi in zip(ref, xis, strict=False)])
    for name in all_names:
        if name in setup_failed:
            point[name] = dict.fromkeys(("median_us", "p99_us", "max_err"), float("nan")) | {
                "failures": len(inputs), "note": setup_failed[name]}
            continue
        ok = st[name] == SOLVED
        err = float(np.abs(moves[name][ok] - ref_moves[ok]).max()) if ok.any() else float("nan")
        point[name] = us_stats(times[name]) | {"max_err": err, "failures": int((~ok).sum())}
    return point


def run_scaling(plan: Plan, progress: Progress) -> dict[str, Any]:
    """Item 4: controller step time and accuracy over the (N, M) grid."""
    names, _ = bench_solvers.available(plan.solvers)
    pts = [scaling_point(n, m, [s for s in names if n < 200 or s not in _SLOW],
                         plan.scaling_s, plan.scaling_rounds, progress)
           for n, m in plan.scaling]
    limit: dict[str, dict[str, int | None]] = {}
    for name in [k for k in pts[0] if isinstance(pts[0][k], dict)]:
        limit[name] = {}
        for m in sorted({p["M"] for p in pts}):
            bad = [p["N"] for p in pts if p["M"] == m and name in p
                   and not (p[name]["max_err"] <= 1e-6 and p[name]["failures"] == 0)]
            limit[name][str(m)] = min(bad) if bad else None
    return {"scaling": pts, "scaling_first_inaccurate_N": limit}


def run_loops(plan: Plan, progress: Progress) -> dict[str, Any]:
    """Items 2 and 3: the loop in real time against cyclictest, and back to back."""
    out: dict[str, Any] = {"loop": {}, "cyclictest": {}, "back_to_back": {}}
    if bench_loop.cyclictest_available() is None:
        out["cyclictest_skipped"] = "cyclictest not found (apt-get install rt-tests)"
    chosen = None
    if plan.tune[1]:
        progress("maglev-rt tune-host at 200 Hz (the wait chosen on this host)")
        out["tune_host"] = tune_host(bench_loop.bench_config(200), *plan.tune)
        chosen = out["tune_host"]["chosen"]
    for rate, secs in plan.loop_s.items():
        key = f"{rate}hz"
        extra = [bench_loop.tuned_alternative(chosen, rate)] if chosen else []
        secs = secs | ({"tuned": secs["sleep-spin"]} if chosen else {})
        fr = bench_loop.floor_rounds(rate, secs, plan.loop_rounds, progress, extra)
        out["loop"][key] = fr["loop"]
        ct = fr["cyclictest"]
        if "cyclictest" in ct:
            out["cyclictest"][key] = ct["cyclictest"] | (
                {"sched_other": ct["cyclictest_other"]} if "cyclictest_other" in ct else {})
        progress(f"{rate} Hz back to back (virtual clock)")
        out["back_to_back"][key] = bench_loop.back_to_back(rate, plan.b2b_s[rate])
    return out


def run_misc(plan: Plan, progress: Progress) -> dict[str, Any]:
    """Item 5: allocation per steady-state cycle, virtual-time simulation speed; profile."""
    progress("allocation per steady-state cycle (tracemalloc)")
    alloc = bench_loop.alloc_per_cycle(*plan.alloc)
    progress("virtual-time simulation speed (default config)")
    speed = bench_loop.sim_speed(plan.b2b_s[200])
    out: dict[str, Any] = {"alloc_bytes_per_cycle": alloc["bytes_per_cycle"], "alloc": alloc,
                           "sim_speed_x_realtime": speed["sim_speed_x_realtime"],
                           "sim_speed": speed}
    if plan.profile:
        progress("profiling back-to-back cycles at 200 Hz (cProfile)")
        out["profiles"] = {"cycle_200hz": _profile(lambda: bench_loop.back_to_back(200, 10.0))}
    return out


#: The parts (``--only``), in the order a full run takes them.
PARTS: dict[str, Callable[[Plan, Progress], dict[str, Any]]] = {
    "qp": run_qp, "scaling": run_scaling, "loop": run_loops, "misc": run_misc}


def run(plan: Plan, progress: Progress | None = None,
        parts: Sequence[str] = tuple(PARTS)) -> dict[str, Any]:
    """Run ``parts`` of the benchmark under ``plan``; the JSON document."""
    progress = progress or Progress()
    t0 = time.perf_counter()
    result: dict[str, Any] = {"machine": machine_info(), "plan": plan.name}
    profiles: dict[str, Any] = {}
    for p in parts:
        part = PARTS[p](plan, progress)
        profiles.update(part.pop("profiles", {}))
        result.update(part)
    result["profiles"] = profiles
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    result["elapsed_s"] = time.perf_counter() - t0
    result["targets"] = evaluate_targets(result)
    return result


def _clean(o: Any) -> Any:
    """JSON-safe: NaN/inf become None, numpy scalars become Python numbers."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    return o


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.bench``."""
    ap = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a short run (minutes)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--out", metavar="PATH", help="write the report (e.g. BENCHMARKS.md)")
    ap.add_argument("--only", nargs="+", choices=tuple(PARTS), help="run only these parts")
    ap.add_argument("--before", metavar="PATH", help="an earlier run's --json: its targets "
                    "fill the report's 'before' column")
    args = ap.parse_args(argv)
    before = json.loads(Path(args.before).read_text()) if args.before else None
    plan = QUICK if args.quick else FULL
    cmd = "python -m tools.bench" + (" " + " ".join(argv if argv is not None else sys.argv[1:]))
    result = run(plan, Progress(), args.only or tuple(PARTS))
    result["command"] = cmd.strip()
    if before is not None:
        result["before"] = before_summary(before)
    doc = _clean(result)
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    if args.out:
        out = Path(args.out)
        out.write_text(render_markdown(doc, keep_analysis(out)))
    for t in doc["targets"]:
        print(f"{'MET ' if t['met'] else 'MISS' if t['met'] is False else 'n/a '} "
              f"{t['target']}: {t['value_text']}")
    print(f"elapsed {doc['elapsed_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
