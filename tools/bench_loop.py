"""The real-time loop against the machine's floor (:func:`floor_rounds`: :func:`loop_run`
and :func:`cyclictest_run` interleaved); back-to-back cycles; allocation; sim speed.

Three lateness comparisons with ``cyclictest``, each like for like where it says so:

- ``lateness_us``: the cycle's start (after the sleep *and* the spin) against its deadline;
  cyclictest's wake against its deadline. Not like for like: the loop spins to the
  deadline after a sliced sleep, cyclictest sleeps once to it.
- ``first_wake_us``: when the loop's sleep returned (before any spin; ``RealClock.woke_ns``)
  against the time it slept to (deadline minus ``spin_s``); cyclictest's wake. Like for
  like: both are a sleep's return against its target.
- ``period_jitter_us``: the time between consecutive cycle starts minus the period, skipped
  periods included (a stall anywhere in a cycle shows); cyclictest's between consecutive
  wakes (from ``-v``'s per-cycle latencies). Like for like. ``stalls_past_period``: the
  intervals longer than two periods (a whole period without a cycle start), both sides.

``python -m tools.bench_loop --help``: the command line.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.config import Config, with_overrides
from maglev_rt.control import qp as qp_module
from maglev_rt.control.qp import WarmStartSolver
from maglev_rt.runtime.clock import RealClock
from maglev_rt.runtime.rt import realtime_knobs
from maglev_rt.runtime.session import Session, build_session
from maglev_rt.runtime.stats import percentiles
from maglev_rt.runtime.supervisor import RUNNING
from maglev_rt.services import tune_host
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


def _telemetry(session: Session, tmp: str) -> tuple[Any, str]:
    """Start the daemon's telemetry writer (file sink only) if the module has landed."""
    try:
        from maglev_rt.services.telemetry import Telemetry

        return Telemetry(session, record_path=Path(tmp) / "bench.rrd", grpc=False,
                         connect_url="").start(), ""
    except Exception as e:  # not landed, or failing: the loop runs without it
        return None, f"telemetry not running ({type(e).__name__}: {e})"


def _first_wakes(clock: object) -> list[int]:
    """Record each wait's first wake-up of a :class:`RealClock` (``woke_ns`` against the time
    the sleep aimed at, ``deadline - spin``), ns, into the returned list (bench-only: the
    wrapper runs after the sleep, inside the spin)."""
    out: list[int] = []
    if not isinstance(clock, RealClock):
        return out
    inner, spin = clock.sleep_until, clock.spin_ns

    def sleep_until(deadline_ns: int, warm: Callable[[], None] | None = None) -> None:
        inner(deadline_ns, warm)
        out.append(clock.woke_ns - (deadline_ns - spin))

    clock.sleep_until = sleep_until  # type: ignore[method-assign]
    return out


def intervals_figures(intervals_us: NDArray[np.float64], period_us: float) -> dict[str, Any]:
    """Period jitter (``|interval - period|`` percentiles, us) and the intervals longer than
    two periods (``stalls_past_period``) of consecutive cycle starts or wakes."""
    return {"period_jitter_us": percentiles(np.abs(intervals_us - period_us)),
            "stalls_past_period": int(np.count_nonzero(intervals_us > 2.0 * period_us)),
            "intervals": int(intervals_us.size)}


def loop_run(rate_hz: int, wake: str, seconds: float, fifo: bool | str = "auto",
             telemetry: bool = True, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The daemon's loop on the real clock for ``seconds`` of wall time.

    A session that faults (it lands and stops) is followed by a fresh one until the time
    is used up, so that a fault does not shorten the measurement; the faults are listed.
    Lateness: every cycle but each session's first (its deadline is "now"); stage times:
    the RUNNING cycles.
    """
    cfg = bench_config(rate_hz, wake, fifo, extra)
    rows: dict[str, list[NDArray]] = {k: [] for k in (*STAGES, "lateness", "skipped",
                                                      "first_wake", "intervals")}
    warnings: list[str] = []
    faults: list[str] = []
    tels: list[Any] = []
    cycles = 0
    t_end = time.monotonic() + seconds
    while (left := t_end - time.monotonic()) > min(0.5, 0.5 * seconds):
        s = build_session(cfg, "real", left)
        wakes = _first_wakes(s.clock)
        with tempfile.TemporaryDirectory() as tmp:
            tel, why = _telemetry(s, tmp) if telemetry else (None, "")
            with realtime_knobs(cfg.loop) as warn:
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
        rows["first_wake"].append(np.asarray(wakes[1:], dtype=float) * 1e-3)
        rows["intervals"].append(np.diff(st.retained("t_s")) * 1e6)
        cycles += int(st.count)
        if s.supervisor.fault_reason:
            faults.append(f"{st.count * cfg.loop.period_s:.1f} s into a session: "
                          f"{s.supervisor.fault_reason}")
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}
    skipped = cat["skipped"]
    return {"lateness": cat["lateness"], "compute": cat["compute_us"],
            "first_wake": cat["first_wake"], "intervals": cat["intervals"],
            "stages": {k: cat[k] for k in STAGES}, "cycles": cycles,
            "late_past_period": int(np.count_nonzero(skipped > 0)),
            "skipped_periods": int(skipped.sum()), "warnings": warnings,
            "telemetry": tels or None, "faults": faults}


def cyclictest_available() -> str | None:
    """Path of ``cyclictest``, or None."""
    return shutil.which("cyclictest")


_VERBOSE_ROW = re.compile(r"^\s*\d+:\s*\d+:\s*(\d+)\s*$")


def cyclictest_run(period_us: int, seconds: float, priority: int | None,
                   max_us: int = 20000) -> dict[str, Any]:
    """``cyclictest -t1 [-p PRIO] -i PERIOD -D SECONDS -q -v -m``: its per-cycle latencies.

    Returns ``{"hist": counts per us (overflows in the last bin, ``max_us + 1``), "max": max
    latency, "cycles": n, "latencies_us": per cycle in order, "cmd": ..., "policy": ...}``
    (cyclictest holds ``/dev/cpu_dma_latency`` at 0 while it runs). Without the privilege
    for ``-p`` it is rerun without priority (``policy`` says so).
    """
    exe = cyclictest_available()
    if exe is None:
        raise FileNotFoundError("cyclictest not found (apt-get install rt-tests)")
    cmd = [exe, "-t1", "-i", str(period_us), "-D", f"{max(1, round(seconds))}", "-q",
           "-v", "-m"]
    policy = "other"
    if priority is not None:
        cmd[2:2] = ["-p", str(priority)]
        policy = f"fifo {priority}"
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 30)
    if p.returncode != 0 and priority is not None:
        res = cyclictest_run(period_us, seconds, None, max_us)
        res["policy"] = f"other (-p {priority} refused: {p.stderr.strip()[:120]})"
        return res
    lat = np.array([int(m.group(1)) for line in p.stdout.splitlines()
                    if (m := _VERBOSE_ROW.match(line))], dtype=np.int64)
    hist = np.bincount(np.minimum(lat, max_us + 1), minlength=max_us + 2)
    return {"hist": hist, "max": float(lat.max()) if lat.size else 0.0,
            "cycles": int(hist.sum()), "latencies_us": lat, "cmd": " ".join(cmd),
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
    ("sleep-spin+dma0", "loop", {"wake": "sleep-spin", "extra": {
        "loop.cpu_dma_latency_us": 0}}),
]


def tuned_alternative(chosen: str, rate_hz: int) -> tuple[str, str, dict[str, Any]]:
    """``maglev-rt tune-host``'s chosen candidate as an alternative at ``rate_hz`` (its
    keys for that period: a full spin is a full spin of the period), key ``"tuned"``."""
    keys = dict(tune_host.candidates(1.0 / rate_hz))[chosen]
    return ("tuned", "loop", {"wake": keys.get("wake", "sleep-spin"), "extra": {
        f"loop.{k}": v for k, v in keys.items() if k != "wake"}})


def floor_rounds(rate_hz: int, seconds: dict[str, float], rounds: int,
                 progress: Callable[[str], None] = lambda s: None,
                 extra: list[tuple[str, str, dict[str, Any]]] | None = None) -> dict[str, Any]:
    """Every alternative at ``rate_hz`` (:data:`ALTERNATIVES` and ``extra``), ``seconds[key]``
    in total each, in ``rounds``.

    Returns ``{"loop": {strategy: ...}, "cyclictest": {...}}`` in the JSON's shape (plus
    per-round ratios of the loop's lateness to cyclictest's, same round).
    """
    have_ct = cyclictest_available() is not None
    alts = [a for a in [*ALTERNATIVES, *(extra or [])]
            if a[0] in seconds and (a[1] == "loop" or have_ct)]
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
        # consecutive wakes: period + the change of latency, within each run
        gaps = np.concatenate([period_us + np.diff(x["latencies_us"]).astype(float)
                               for x in runs])
        out["cyclictest"][key] = hist_pct(hist, max(x["max"] for x in runs)) | {
            "policy": runs[0]["policy"], "cycles": int(hist.sum()), "cmd": runs[0]["cmd"],
            "seconds": seconds[key], "per_round": ct_rounds[key],
            # wakes later than one period: the machine's own share of "late past the period"
            "late_past_period": int(hist[period_us:].sum()),
            **intervals_figures(gaps, period_us)}
    for key in (a[0] for a in alts if a[1] == "loop"):
        runs = pool[key]
        per_round = [percentiles(x["lateness"]) for x in runs]
        entry: dict[str, Any] = {
            "lateness_us": percentiles(np.concatenate([x["lateness"] for x in runs])),
            "first_wake_us": percentiles(np.concatenate([x["first_wake"] for x in runs])),
            **intervals_figures(np.concatenate([x["intervals"] for x in runs]), period_us),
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


def _row(name: str, e: dict[str, Any], b2b_p99: float | None) -> str:
    """One alternative's line of :func:`main`'s table."""
    f = lambda d, k="p99": f"{d[k]:8.1f}" if d else "       -"  # noqa: E731
    cyc = e.get("cycle_us")
    ratio = f"{cyc['p99'] / b2b_p99:6.2f}x" if cyc and b2b_p99 else "      -"
    return (f"{name:26s} {f(cyc, 'p50')} {f(cyc)} {ratio} {f(e.get('lateness_us'))} "
            f"{f(e.get('first_wake_us'))} {f(e.get('period_jitter_us'))} "
            f"{e.get('stalls_past_period', '-'):>7}")


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.bench_loop``: the loop against cyclictest, interleaved in rounds."""
    names = [a[0] for a in ALTERNATIVES]
    ap = argparse.ArgumentParser(
        prog="python -m tools.bench_loop", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The daemon's loop (default configuration, simulated rig, real clock) "
        "against cyclictest, alternatives interleaved in rounds, and the same cycles back "
        "to back on the virtual clock. Per alternative: cycle compute p50/p99 and its p99 "
        "over back to back's, the wake lateness p99 (after the spin), the first wake-up's "
        "p99 (the sleep's return, before any spin: cyclictest's measure), the period jitter "
        "p99 (consecutive cycle starts, skipped periods included) and the stalls past a "
        "period (intervals over two periods), all us.",
        epilog="alternatives: " + ", ".join(names) + "\n\nexample: python -m tools.bench_loop "
        "--rate 1000 --seconds 5 --alternatives cyclictest sleep-spin sleep-spin+dma0")
    ap.add_argument("--rate", type=int, default=200, choices=(200, 1000), help="loop rate, Hz")
    ap.add_argument("--seconds", type=float, default=5.0,
                    help="wall time of each alternative in total, s (default 5)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds (default 2)")
    ap.add_argument("--alternatives", nargs="+", choices=names, metavar="NAME",
                    default=["cyclictest", "sleep-spin"], help="what to run (see below)")
    ap.add_argument("--b2b-seconds", type=float, default=5.0,
                    help="simulated seconds of the back-to-back run (default 5)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    a = ap.parse_args(argv)
    if a.seconds <= 0 or a.rounds < 1 or a.b2b_seconds <= 0:
        ap.error("--seconds and --b2b-seconds must be > 0, --rounds >= 1")
    res = floor_rounds(a.rate, dict.fromkeys(a.alternatives, a.seconds), a.rounds,
                       lambda m: print(m, file=sys.stderr))
    b2b = back_to_back(a.rate, a.b2b_seconds)
    b2b_p99 = b2b["stages_us"]["compute_us"]["p99"]
    print(f"{a.rate} Hz, {a.rounds} rounds; back to back cycle p50 / p99 "
          f"{b2b['stages_us']['compute_us']['p50']:.1f} / {b2b_p99:.1f} us")
    print(f"{'':26s} {'cyc p50':>8} {'cyc p99':>8} {'/b2b':>7} {'late p99':>8} "
          f"{'1st wake':>8} {'jitter':>8} {'stalls':>7}")
    for k, e in res["cyclictest"].items():
        print(_row(k, {"lateness_us": e, "first_wake_us": e} | e, None))
    for k, e in res["loop"].items():
        print(_row(k, e, b2b_p99))
    if a.json:
        Path(a.json).write_text(json.dumps({"rate_hz": a.rate, "back_to_back": b2b} | res,
                                           indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
