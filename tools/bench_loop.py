"""The real-time loop against the machine's floor (:func:`floor_rounds`: :func:`loop_run`
and :func:`cyclictest_run` interleaved); back-to-back cycles; allocation; sim speed."""

from __future__ import annotations

import contextlib
import inspect
import shutil
import subprocess
import tempfile
import time
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.config import Config, with_overrides
from maglev_rt.control import qp as qp_module
from maglev_rt.control.qp import WarmStartSolver
from maglev_rt.runtime.rt import apply_realtime, release_realtime
from maglev_rt.runtime.session import Session, build_session
from maglev_rt.runtime.stats import percentiles
from maglev_rt.runtime.supervisor import RUNNING
from tools.bench_solvers import rotated
from tools.qp_sequence import PROFILE

STAGES = ("read_us", "estimate_us", "control_us", "write_us", "compute_us", "qp_us")


def bench_config(rate_hz: int, wake: str = "sleep-spin", fifo: bool | str = "auto",
                 extra: dict[str, Any] | None = None) -> Config:
    """The daemon's default configuration at ``rate_hz``, driven hard, 0.01 V sensor noise.

    200 Hz: the default tuning, 0.85 V steps and reversals repeated (the QP's constraints bind
    at every reversal). 1 kHz: ``docs/examples/1khz.toml`` with the default solver (the
    default N=20 is a 20 ms horizon there, which loses the sphere on a 0.2 V step) and a
    +-0.2 V profile (the 0.85 V reversals need N=100 at 1 kHz). ``fifo``: ``loop.sched_fifo``.
    """
    ov: dict[str, Any] = {"hal.sim.noise_std_v": 0.01, "loop.wake": wake,
                          "loop.sched_fifo": fifo, "safety.landing_timeout_s": 0.5,
                          "safety.landing_y_v": 0.0, "reference.repeat": True}
    if rate_hz == 200:
        ov.update({"reference.profile": PROFILE})
    else:
        ov.update({"loop.period_s": 1.0 / rate_hz, "controller.model": "derived",
                   "controller.prediction_horizon": 50, "controller.control_horizon": 10,
                   "estimator.kind": "kalman", "estimator.measurement_std_v": 0.01,
                   "reference.profile": [{"t_s": 0.0, "r_v": 0.0}, {"t_s": 1.0, "r_v": 0.2},
                                         {"t_s": 4.0, "r_v": -0.2}, {"t_s": 7.0, "r_v": 0.0}]})
    return with_overrides(Config(), ov | (extra or {}))


@contextlib.contextmanager
def realtime_knobs(cfg: Config) -> Iterator[list[str]]:
    """Apply ``cfg.loop``'s real-time knobs like ``maglev-rt run``; undo them after."""
    params = inspect.signature(apply_realtime).parameters
    kw = {k: getattr(cfg.loop, k) for k in params if hasattr(cfg.loop, k)}
    rep = apply_realtime(**kw)
    try:
        yield rep.warnings
    finally:
        release_realtime(cfg.loop.gc_freeze, rep)  # every knob back as it was


def _telemetry(session: Session, tmp: str) -> tuple[Any, str]:
    """Start the daemon's telemetry writer (file sink only) if the module has landed."""
    try:
        from maglev_rt.services.telemetry import Telemetry

        return Telemetry(session, record_path=Path(tmp) / "bench.rrd", grpc=False,
                         connect_url="").start(), ""
    except Exception as e:  # not landed, or failing: the loop runs without it
        return None, f"telemetry not running ({type(e).__name__}: {e})"


def loop_run(rate_hz: int, wake: str, seconds: float, fifo: bool | str = "auto",
             telemetry: bool = True, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The daemon's loop on the real clock for ``seconds`` of wall time.

    A session that faults (it lands and stops) is followed by a fresh one until the time
    is used up, so that a fault does not shorten the measurement; the faults are listed.
    Lateness: every cycle but each session's first (its deadline is "now"); stage times:
    the RUNNING cycles.
    """
    cfg = bench_config(rate_hz, wake, fifo, extra)
    rows: dict[str, list[NDArray]] = {k: [] for k in (*STAGES, "lateness", "skipped")}
    warnings: list[str] = []
    faults: list[str] = []
    tels: list[Any] = []
    cycles = 0
    t_end = time.monotonic() + seconds
    while (left := t_end - time.monotonic()) > min(0.5, 0.5 * seconds):
        s = build_session(cfg, "real", left)
        with tempfile.TemporaryDirectory() as tmp:
            tel, why = _telemetry(s, tmp) if telemetry else (None, "")
            with realtime_knobs(cfg) as warn:
                s.run()
            if tel is not None:
                try:
                    summ = tel.close()
                    tels.append({k: summ.get(k) for k in ("sent_rows", "dropped_rows", "errors")})
                except Exception as e:
                    why = f"telemetry close failed ({type(e).__name__}: {e})"
        warnings += [w for w in [*warn, why] if w and w not in warnings]
        st = s.stats
        running = st.retained("state") == RUNNING
        for k in STAGES:
            rows[k].append(st.retained(k)[running])
        rows["lateness"].append(st.retained("lateness_us")[1:])
        rows["skipped"].append(st.retained("skipped"))
        cycles += int(st.count)
        if s.supervisor.fault_reason:
            faults.append(f"{st.count * cfg.loop.period_s:.1f} s into a session: "
                          f"{s.supervisor.fault_reason}")
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}
    skipped = cat["skipped"]
    return {"lateness": cat["lateness"], "compute": cat["compute_us"],
            "stages": {k: cat[k] for k in STAGES}, "cycles": cycles,
            "late_past_period": int(np.count_nonzero(skipped > 0)),
            "skipped_periods": int(skipped.sum()), "warnings": warnings,
            "telemetry": tels or None, "faults": faults}


def cyclictest_available() -> str | None:
    """Path of ``cyclictest``, or None."""
    return shutil.which("cyclictest")


def cyclictest_run(period_us: int, seconds: float, priority: int | None,
                   max_us: int = 20000) -> dict[str, Any]:
    """``cyclictest -t1 [-p PRIO] -i PERIOD -D SECONDS -q -h MAX -m``; its histogram.

    Returns ``{"hist": counts per us (overflows in the last bin), "max": max latency,
    "cycles": n, "cmd": ..., "policy": ...}``. Without the privilege for ``-p`` it is
    rerun without priority (``policy`` says so).
    """
    exe = cyclictest_available()
    if exe is None:
        raise FileNotFoundError("cyclictest not found (apt-get install rt-tests)")
    cmd = [exe, "-t1", "-i", str(period_us), "-D", f"{max(1, round(seconds))}", "-q",
           "-h", str(max_us), "-m"]
    policy = "other"
    if priority is not None:
        cmd[2:2] = ["-p", str(priority)]
        policy = f"fifo {priority}"
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 30)
    if p.returncode != 0 and priority is not None:
        res = cyclictest_run(period_us, seconds, None, max_us)
        res["policy"] = f"other (-p {priority} refused: {p.stderr.strip()[:120]})"
        return res
    hist = np.zeros(max_us + 2, dtype=np.int64)
    mx = 0.0
    for line in p.stdout.splitlines():
        if line.startswith("# Max Latencies:"):
            mx = float(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows:"):
            hist[-1] = int(line.split(":")[1].split()[0])
        elif line and line[0].isdigit():
            a, b = line.split()[:2]
            hist[int(a)] += int(b)
    return {"hist": hist, "max": mx, "cycles": int(hist.sum()), "cmd": " ".join(cmd),
            "policy": policy}


def hist_pct(hist: NDArray[np.int64], mx: float) -> dict[str, float]:
    """p50/p99/max of a 1-us histogram (cyclictest's latencies are whole microseconds)."""
    c = np.cumsum(hist)
    if c[-1] == 0:
        return {"p50": 0.0, "p99": 0.0, "max": mx}
    return {"p50": float(np.searchsorted(c, 0.5 * c[-1])),
            "p99": float(np.searchsorted(c, 0.99 * c[-1])), "max": mx}


#: The alternatives measured at each rate: (key, kind, options). The first loop entry is
#: the daemon's default (sleep-spin, ``sched_fifo = "auto"``: SCHED_FIFO where permitted,
#: telemetry on); ``+fifo`` asks for SCHED_FIFO explicitly (true), ``+other`` forces the
#: normal scheduler (false: the default before ``"auto"``).
ALTERNATIVES: list[tuple[str, str, dict[str, Any]]] = [
    ("cyclictest", "ct", {"priority": 50}),
    ("cyclictest_other", "ct", {"priority": None}),
    ("sleep-spin", "loop", {"wake": "sleep-spin"}),
    ("sleep", "loop", {"wake": "sleep"}),
    ("sleep-spin+fifo", "loop", {"wake": "sleep-spin", "fifo": True}),
    ("sleep-spin+other", "loop", {"wake": "sleep-spin", "fifo": False}),
    ("sleep-spin-no-telemetry", "loop", {"wake": "sleep-spin", "telemetry": False}),
    ("sleep-spin-no-prewarm", "loop", {"wake": "sleep-spin", "extra": {"loop.prewarm": False}}),
    ("sleep-spin-one-sleep", "loop", {"wake": "sleep-spin", "extra": {
        "loop.sleep_slice_s": 0.0}}),
    ("sleep-spin+daqp", "loop", {"wake": "sleep-spin", "extra": {
        "controller.solver": "daqp", "controller.warm_start": False}}),
    ("sleep-spin+fifo+daqp", "loop", {"wake": "sleep-spin", "fifo": True, "extra": {
        "controller.solver": "daqp", "controller.warm_start": False}}),
]


def floor_rounds(rate_hz: int, seconds: dict[str, float], rounds: int,
                 progress: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """Every alternative at ``rate_hz``, ``seconds[key]`` in total each, in ``rounds``.

    Returns ``{"loop": {strategy: ...}, "cyclictest": {...}}`` in the JSON's shape (plus
    per-round ratios of the loop's lateness to cyclictest's, same round).
    """
    have_ct = cyclictest_available() is not None
    alts = [a for a in ALTERNATIVES if a[0] in seconds and (a[1] == "loop" or have_ct)]
    period_us = round(1e6 / rate_hz)
    pool: dict[str, list[dict[str, Any]]] = {a[0]: [] for a in alts}
    for r in range(rounds):
        for key, kind, opt in rotated(alts, r):
            sec = seconds[key] / rounds
            progress(f"{rate_hz} Hz round {r + 1}/{rounds}: {key} ({sec:.0f} s)")
            pool[key].append(cyclictest_run(period_us, sec, opt["priority"]) if kind == "ct"
                             else loop_run(rate_hz, opt["wake"], sec, opt.get("fifo", "auto"),
                                           opt.get("telemetry", True), opt.get("extra")))
    out: dict[str, Any] = {"loop": {}, "cyclictest": {}}
    ct_rounds: dict[str, list[dict[str, float]]] = {}
    for key in (a[0] for a in alts if a[1] == "ct"):
        runs = pool[key]
        hist = np.sum([x["hist"] for x in runs], axis=0)
        ct_rounds[key] = [hist_pct(x["hist"], x["max"]) for x in runs]
        out["cyclictest"][key] = hist_pct(hist, max(x["max"] for x in runs)) | {
            "policy": runs[0]["policy"], "cycles": int(hist.sum()), "cmd": runs[0]["cmd"],
            "seconds": seconds[key], "per_round": ct_rounds[key],
            # wakes later than one period: the machine's own share of "late past the period"
            "late_past_period": int(hist[period_us:].sum())}
    for key in (a[0] for a in alts if a[1] == "loop"):
        runs = pool[key]
        per_round = [percentiles(x["lateness"]) for x in runs]
        entry: dict[str, Any] = {
            "lateness_us": percentiles(np.concatenate([x["lateness"] for x in runs])),
            "cycle_us": percentiles(np.concatenate([x["compute"] for x in runs])),
            **{k: int(sum(x[k] for x in runs))
               for k in ("late_past_period", "cycles", "skipped_periods")},
            "seconds": seconds[key],
            "stages_us": {k: percentiles(np.concatenate([x["stages"][k] for x in runs]))
                          for k in STAGES},
            "warnings": sorted({w for x in runs for w in x["warnings"]}),
            "faults": [f for x in runs for f in x["faults"]],
            "telemetry": [t for x in runs for t in (x["telemetry"] or [])]}
        if "cyclictest" in ct_rounds:
            entry["ratio_p99_to_cyclictest_per_round"] = [
                lr["p99"] / max(c["p99"], 1e-9)
                for lr, c in zip(per_round, ct_rounds["cyclictest"], strict=True)]
        out["loop"][key] = entry
    return out


def back_to_back(rate_hz: int, sim_seconds: float) -> dict[str, Any]:
    """The same cycles on the virtual clock, back to back: stage times of the RUNNING cycles
    and sim speed; the limiter (inside ``write_us`` in the loop) timed alone."""
    cfg = bench_config(rate_hz)
    s = build_session(cfg, "virtual", sim_seconds)
    t0 = time.perf_counter()
    s.run()
    wall = time.perf_counter() - t0
    st = s.stats
    simulated = st.count * cfg.loop.period_s
    lim = s.loop.limiter
    n = 20000
    u = lim.u_v
    t1 = time.perf_counter_ns()
    for _ in range(n):
        lim.limit(u)
    limit_us = (time.perf_counter_ns() - t1) * 1e-3 / n
    keep = st.retained("state") == RUNNING
    return {"stages_us": {k: percentiles(st.retained(k)[keep]) for k in STAGES},
            "limits_us_mean": limit_us, "cycles": int(st.count),
            "wall_s": wall, "simulated_s": simulated, "sim_speed_x_realtime": simulated / wall}


def sim_speed(seconds: float, runs: int = 5) -> dict[str, Any]:
    """Virtual-clock runs of ``config.toml``'s defaults: x real time.

    A run is short enough for one stall of the guest to move it: ``runs`` runs, and the
    median's speed is ``sim_speed_x_realtime`` (each run's in ``runs_x_realtime``)."""
    cfg = Config()
    out = []
    for _ in range(runs):
        s = build_session(cfg, "virtual", seconds)
        t0 = time.perf_counter()
        s.run()
        wall = time.perf_counter() - t0
        s.device.close()
        out.append((wall, s.stats.count * cfg.loop.period_s, int(s.stats.count)))
    wall, simulated, cycles = sorted(out)[len(out) // 2]
    return {"simulated_s": simulated, "wall_s": wall, "sim_speed_x_realtime": simulated / wall,
            "cycles": cycles, "runs_x_realtime": [sim / w for w, sim, _ in out]}


def alloc_per_cycle(warmup_cycles: int, cycles: int) -> dict[str, Any]:
    """Bytes allocated per steady-state cycle of the 200 Hz loop (virtual clock).

    After ``warmup_cycles`` (``factor_cache_sets_during_warmup``: the warm start's cached
    sets along the way), ``tracemalloc`` traces ``cycles`` cycles: each one's traced peak
    above its start is what it allocated at least, the total after minus before what they
    kept; the second half's on its own (a value kept once shows only in the whole window,
    growth in both). ``factor_cache_bytes_per_set``: the cache's traced growth per new set.
    """
    cfg = bench_config(200)
    s = build_session(cfg, "virtual", 1e6, stats_capacity=4096)
    loop, clock = s.loop, s.clock
    period = loop.period_ns
    deadline = clock.now_ns()
    loop.start(deadline)

    def one() -> None:
        nonlocal deadline
        clock.sleep_until(deadline)
        loop.cycle(deadline)
        deadline += period

    def sets() -> int:  # the warm start's cached sets (of the bound solver: a bank's changes)
        solver = s.controller.solver
        return solver.cached_sets() if isinstance(solver, WarmStartSolver) else 0

    # how many sets the cache had met after 1/8, 1/4, 1/2 and all of the warm-up
    marks = {warmup_cycles * q // 8 for q in (1, 2, 4, 8)}
    met: list[list[int]] = []
    for i in range(1, warmup_cycles + 1):
        one()
        if i in marks:
            met.append([i, sets()])
    sets_before = sets()
    # before the trace starts: they are the measurement's, not the loop's
    peaks = np.empty(cycles)
    mid = np.zeros(2, dtype=np.int64)  # traced total and cache sets after the first half
    half = cycles // 2
    tracemalloc.start(10)
    try:
        before = tracemalloc.take_snapshot()
        start_total = tracemalloc.get_traced_memory()[0]
        for i in range(cycles):
            if i == half:
                mid[0] = tracemalloc.get_traced_memory()[0]
                mid[1] = sets()
            cur = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()  # after reading cur: the reading allocates nothing more
            one()
            peaks[i] = tracemalloc.get_traced_memory()[1] - cur
        end_total = tracemalloc.get_traced_memory()[0]
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    # what the factor cache kept (new active sets met; bounded by its cache_size) and the rest
    # (its entries' arrays are made in the QP's modules, maglev_rt/control/qp*.py)
    in_qp = [tracemalloc.Filter(True, str(Path(qp_module.__file__).with_name("qp*.py")))]
    cache_net = sum(d.size_diff for d in after.filter_traces(in_qp).compare_to(
        before.filter_traces(in_qp), "filename"))
    sets_after = sets()
    per_set = cache_net / (sets_after - sets_before) if sets_after > sets_before else 0.0
    cache_size = getattr(s.controller.solver, "cache_size", 0)
    s.device.close()
    return {"bytes_per_cycle": float(peaks.mean()), "max_bytes_in_a_cycle": float(peaks.max()),
            "cycles_allocating": int(np.count_nonzero(peaks > 0)),
            "net_bytes_per_cycle": (end_total - start_total) / cycles, "cycles": cycles,
            "net_bytes_per_cycle_factor_cache": cache_net / cycles,
            "net_bytes_per_cycle_other": (end_total - start_total - cache_net) / cycles,
            "factor_cache_sets": [sets_before, sets_after],
            "factor_cache_sets_during_warmup": met, "warmup_cycles": warmup_cycles,
            "net_bytes_per_cycle_second_half": float(end_total - mid[0]) / (cycles - half),
            "factor_cache_sets_second_half": [int(mid[1]), sets_after],
            "factor_cache_bytes_per_set": per_set,
            "factor_cache_bound_bytes": per_set * cache_size}
