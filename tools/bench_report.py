"""The issue's targets, judged from a benchmark result, and ``BENCHMARKS.md``.

One piece (over 450 lines) because every table reads the same JSON document's shape and
the targets judge the figures the tables show: split, each half would restate the other.

:func:`render_markdown` writes every table from the JSON document. The analysis (what
limits a missed target and what would fix it) cannot be generated: it lives in the
existing ``BENCHMARKS.md`` between ``<!-- analysis -->`` and ``<!-- /analysis -->`` and is
carried over when the file is rewritten (:func:`keep_analysis`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tools import md_table

BEGIN, END = "<!-- analysis -->", "<!-- /analysis -->"


def _get(d: Any, *path: str) -> Any:
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def _target(key: str, value: float | None, met: bool | None, text: str,
            margin: str) -> dict[str, Any]:
    """Target ``key``'s row (``margin``, by how much it was missed, only kept when missed)."""
    return {"key": key, "target": TARGETS[key], "value": value, "met": met,
            "value_text": text, "margin": margin if met is False else ""}


#: What the allocation trace's whole window may keep and still count as "0 B retained per
#: cycle": values kept once (an attribute's int replaced during the trace, ~32 B each), not
#: growth (judged on the second half of the window).
ONCE_KEPT_BYTES = 1024

#: The targets (issue 28's, with issue 13's that still stand): key -> name. The report's
#: "before" column is another run's JSON judged by the same code (``tools.bench --before``).
TARGETS: dict[str, str] = {
    "qp_median": "maglev_rt QP step median under 1 us (recorded sequence)",
    "qp_p99": "maglev_rt QP step p99 under 5 us, interleaved with the other solvers",
    "p99_us": "maglev_rt QP p99 within 2x of daqp's p99 (recorded sequence)",
    "median_us": "maglev_rt QP median within 1.2x of daqp's (recorded sequence)",
    "exact": "maglev_rt QP exact to 1e-9 V against the certified optimum (recorded sequence)",
    "scaling": "scaling: exact to 1e-6 V, no failed step, up to N=200 for M=2, 4, 10",
    "n100": "scaling: median controller step at N=100 under 50 us (M=2, 4, 10)",
    "cycle": "200 Hz cycle compute p99 under 150 us and at most 1.5x back to back's p99 "
             "(the wait tune-host chose, else the default)",
    "1khz": "1 kHz (docs/examples/1khz.toml, default solver): no deadline fault, stalls "
            "past a period (every stall: intervals between cycle starts over two periods) "
            "no more than cyclictest's",
    "wake": "wake lateness p99 at 200 Hz, default configuration, no worse than cyclictest's "
            "(where SCHED_FIFO is permitted)",
    "alloc": "allocation: 0 B retained per steady-state cycle, transient under 256 B per cycle",
    "sim": "virtual time at least 300x real time (default configuration)",
}


def judged_loop(r: dict[str, Any], rate: str) -> tuple[str, dict[str, Any] | None]:
    """The loop alternative the targets judge at ``rate``: ``tuned`` (tune-host's choice)
    when the run has it, else the default ``sleep-spin``."""
    loop = _get(r, "loop", rate) or {}
    name = "tuned" if "tuned" in loop else "sleep-spin"
    return name, loop.get(name)


def evaluate_targets(r: dict[str, Any]) -> list[dict[str, Any]]:
    """Each of :data:`TARGETS`: measured value, met or not, by how much, its figure before."""
    out = []
    ours, dq = _get(r, "qp", "maglev_rt"), _get(r, "qp", "daqp")
    if ours:
        m, p = ours["median_us"], ours["p99_us"]
        out.append(_target("qp_median", m, m < 1.0, f"median {m:.2f} us",
                           f"missed by {m - 1.0:.2f} us"))
        out.append(_target("qp_p99", p, p < 5.0, f"p99 {p:.2f} us", f"missed by {p - 5:.2f} us"))
    for key, lim in (("p99_us", 2.0), ("median_us", 1.2)):
        if ours and dq:
            ratio = ours[key] / dq[key]
            out.append(_target(key, ratio, ratio <= lim,
                               f"{ours[key]:.1f} us vs {dq[key]:.1f} us = {ratio:.2f}x",
                               f"missed by {ratio / lim:.2f}x"))
    if ours and ours.get("max_err") is not None:
        e = ours["max_err"]
        out.append(_target("exact", e, e <= 1e-9, f"max error {e:.1e} V",
                           f"missed by {e / 1e-9:.1f}x"))
    sc = r.get("scaling") or []
    lim = _get(r, "scaling_first_inaccurate_N", "maglev_rt")
    if sc and lim is not None:
        top = max(p["N"] for p in sc)
        bad = {m: n for m, n in lim.items() if n is not None}
        text = ("accurate at every point, N up to " + str(top) if not bad else
                "first inaccurate N: " + ", ".join(f"M={m}: {n}" for m, n in bad.items()))
        worst = max((p["maglev_rt"]["max_err"] for p in sc if "maglev_rt" in p
                     and p["maglev_rt"]["max_err"] is not None), default=float("nan"))
        out.append(_target("scaling", worst, not bad and top >= 200,
                           f"{text} (max error {worst:.0e} V)",
                           "" if bad else f"grid stops at N={top}"))
    at100 = {p["M"]: p["maglev_rt"]["median_us"] for p in sc if p["N"] == 100 and "maglev_rt" in p}
    if at100:
        worst = max(at100.values())
        out.append(_target("n100", worst, worst < 50.0,
                           " / ".join(f"{v:.1f}" for v in at100.values())
                           + " us (M=" + " / ".join(str(m) for m in at100) + ")",
                           f"missed by {worst - 50:.1f} us"))
    name, e = judged_loop(r, "200hz")
    b2b = _get(r, "back_to_back", "200hz", "stages_us", "compute_us", "p99")
    if e and b2b:
        c = e["cycle_us"]["p99"]
        ratio = c / b2b
        out.append(_target("cycle", c, c < 150.0 and ratio <= 1.5,
                           f"{name}: p99 {c:.1f} us = {ratio:.2f}x back to back's {b2b:.1f} us",
                           "; ".join(x for x in (
                               f"{c - 150:.1f} us over 150" if c >= 150 else "",
                               f"{ratio / 1.5:.2f}x over 1.5x" if ratio > 1.5 else "") if x)))
    name, e = judged_loop(r, "1000hz")
    ct = _get(r, "cyclictest", "1000hz")
    if e:
        deadline = [f for f in e.get("faults") or [] if "deadline" in f]
        stalls = e.get("stalls_past_period", e["late_past_period"])  # older runs: skips only
        ct_stalls = ct.get("stalls_past_period", ct.get("late_past_period")) if ct else None
        few = ct_stalls is not None and stalls <= ct_stalls
        met = not deadline and not e.get("faults") and few
        out.append(_target("1khz", stalls, met,
                           f"{name}: {len(deadline)} deadline faults ({len(e.get('faults') or [])}"
                           f" in all) in {e.get('seconds', 0):g} s; {stalls} stalls in "
                           f"{e['cycles']} cycles vs cyclictest {ct_stalls}"
                           + ("" if "stalls_past_period" in e else
                              " (an older run: skipped periods only)"),
                           "; ".join(x for x in (
                               f"{len(e.get('faults') or [])} faults" if e.get("faults") else "",
                               "" if few else "more stalls than cyclictest") if x)))
    lp = _get(r, "loop", "200hz", "sleep-spin")
    cp = _get(r, "cyclictest", "200hz", "p99")
    if lp and cp:
        refused = any("SCHED_FIFO" in w for w in lp.get("warnings") or [])
        ratio = lp["lateness_us"]["p99"] / cp
        out.append(_target("wake", ratio, None if refused else ratio <= 1.0,
                           f"{lp['lateness_us']['p99']:.1f} us vs cyclictest {cp:.0f} us = "
                           f"{ratio:.2f}x" + (" (SCHED_FIFO not permitted: normal scheduler)"
                                              if refused else " (SCHED_FIFO)"),
                           f"missed by {ratio:.2f}x"))
    al = r.get("alloc")
    if al:
        # what grows with the cycles shows in the second half too; a value kept once (an
        # attribute's int replaced in the trace) only in the whole window, which may keep a
        # few of them (ONCE_KEPT_BYTES) but no more
        a, net, cycles = al["bytes_per_cycle"], al["net_bytes_per_cycle"], al["cycles"]
        grows = al["net_bytes_per_cycle_second_half"]
        met = (grows <= 0.0 and net * cycles <= ONCE_KEPT_BYTES) and a < 256.0
        out.append(_target("alloc", a, met,
                           f"{net:.2f} B/cycle kept ({al['net_bytes_per_cycle_factor_cache']:.2f}"
                           f" of them by the warm start's factor cache); second half "
                           f"{grows:.2f} B/cycle, {a:.0f} B transient per cycle",
                           "; ".join(x for x in (
                               f"{grows:.2f} B/cycle kept" if grows > 0 else "",
                               f"{net * cycles:.0f} B kept in the window"
                               if net * cycles > ONCE_KEPT_BYTES else "",
                               f"transient {a / 256:.2f}x the limit" if a >= 256 else "") if x)))
    sp = r.get("sim_speed_x_realtime")
    if sp is not None:
        out.append(_target("sim", sp, sp >= 300, f"{sp:.0f}x", f"missed by {300 / sp:.2f}x"))
    return out


def before_summary(b: dict[str, Any]) -> dict[str, Any]:
    """An earlier run's document as the report's ``before``: its commit, plan, date, CPU,
    and its targets judged by this code."""
    m = b.get("machine", {})
    return {"commit": m.get("git_commit"), "plan": b.get("plan"), "date": m.get("date"),
            "cpu": m.get("cpu"), "targets": evaluate_targets(b)}


def _f(v: Any, fmt: str = ".1f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float | int):
        return format(v, fmt)
    return str(v)


def _pct3(d: dict[str, float] | None, fmt: str = ".1f") -> str:
    if not d:
        return "-"
    return f"{_f(d.get('p50'), fmt)} / {_f(d.get('p99'), fmt)} / {_f(d.get('max'), fmt)}"


def _rounds(v: list[float] | None, fmt: str = ".2f") -> str:
    return ", ".join(format(x, fmt) for x in v) if v else "-"


def keep_analysis(path: Path) -> str:
    """The hand-written analysis block of an existing report (with its markers), or a stub."""
    if path.exists():
        text = path.read_text()
        i, j = text.find(BEGIN), text.find(END)
        if 0 <= i < j:
            return text[i:j + len(END)]
    return f"{BEGIN}\n_(analysis not written yet)_\n{END}"


def like_for_like(r: dict[str, Any]) -> list[str]:
    """Section 3's like-for-like tables: the first wake-up and the period jitter."""
    loop = r.get("loop") or {}
    L = ["### Like for like", "",
         "Which comparison is which: section 3's lateness is the cycle's start (after the "
         "sliced sleep *and* the spin to the deadline) against cyclictest's single sleep: "
         "not like for like. Here, like for like: **first wake-up** = when the loop's sleep "
         "returned (before any spin) against the time it slept to (the deadline minus "
         "`loop.spin_s`), beside cyclictest's wake against its deadline; **period jitter** = "
         "|time between consecutive cycle starts - period|, skipped periods included (a "
         "stall anywhere in a cycle shows), beside the same of cyclictest's consecutive "
         "wakes (its per-cycle latencies, `-v`); **stalls** = intervals over two periods "
         "(a whole period without a cycle start), both sides. us, p50 / p99 / max; ratios: "
         "loop p99 / cyclictest p99 (SCHED_FIFO 50; cyclictest also holds "
         "`/dev/cpu_dma_latency` at 0 while it runs, the loop only with "
         "`loop.cpu_dma_latency_us = 0`).", ""]
    for rate, strat in loop.items():
        ct = _get(r, "cyclictest", rate) or {}
        cw, cj = ct.get("p99"), _get(ct, "period_jitter_us", "p99")

        def ratio(v: float | None, ref: float | None) -> str:
            return f"{v / ref:.2f}x" if v is not None and ref else "-"

        rows = [[f"cyclictest ({ct.get('policy')})", _pct3(ct, ".0f"), "1",
                 _pct3(ct.get("period_jitter_us"), ".0f"), "1",
                 f"{ct.get('stalls_past_period', '-')} / {ct.get('intervals', '-')}"]] if ct else []
        rows += [[f"loop {name}", _pct3(e.get("first_wake_us")),
                  ratio(_get(e, "first_wake_us", "p99"), cw), _pct3(e.get("period_jitter_us")),
                  ratio(_get(e, "period_jitter_us", "p99"), cj),
                  f"{e.get('stalls_past_period', '-')} / {e.get('intervals', '-')}"]
                 for name, e in strat.items()]
        L += [f"**{rate}**", "", *md_table(
            ["alternative", "first wake-up", "p99 / cyclictest", "period jitter",
             "p99 / cyclictest", "stalls / intervals"], rows), ""]
    return L


def peers(r: dict[str, Any]) -> list[str]:
    """Section 1's peer table: qpOASES's hot start, daqp and proxsuite against maglev_rt."""
    pr = r.get("qp_peers")
    if not pr:
        return []
    o = _get(r, "qp", "maglev_rt") or {}
    rows = [["maglev_rt", _f(o.get("median_us"), ".2f"), _f(o.get("p99_us"), ".2f"), "1", "1",
             _f(o.get("max_err"), ".1e"), o.get("failures"), ""]]
    rows += [[n, _f(v["median_us"], ".2f"), _f(v["p99_us"], ".2f"), _f(v["median_ratio"], ".2f"),
             _f(v["p99_ratio"], ".2f"), _f(v["max_err"], ".1e"), v["failures"], v["note"] or ""]
            if "skipped" not in v else [n, "-", "-", "-", "-", "-", "-", f"skipped: {v['skipped']}"]
            for n, v in pr.items()]
    return ["### Peers", "",
            "The same rounds as above, each peer's median and p99 over maglev_rt's (all rounds "
            "pooled): `qpoases` is qpOASES's `QProblem` with `Options::setToMPC()`, `init` once "
            "and `hotstart` each step through a C++ binding of its library "
            "(`tools/qpoases_hot.cpp`, ctypes; `cmeel-qpoases`), `daqp` its `Model` updated "
            "each step, `proxsuite` dense proxqp warm started from its previous result. "
            "Failures: solves not `SOLVED` (for qpOASES a returnValue other than "
            "SUCCESSFUL_RETURN, or an answer outside the bounds); they are left out of the "
            "max error.", "",
            *md_table(["peer", "median us", "p99 us", "median / maglev_rt", "p99 / maglev_rt",
                       "max error V", "failures", "note"], rows)]


def tuned_wait(r: dict[str, Any]) -> list[str]:
    """The ``tune-host`` run that chose the ``tuned`` alternative's wait."""
    th = r.get("tune_host")
    if not th:
        return []
    return ["### The wait chosen on this host", "",
            f"`maglev-rt tune-host` at 200 Hz (the section's configuration, {th['rounds']} "
            f"rounds of {th['seconds']:g} s per candidate, interleaved with back to back, "
            f"whose cycle p99 was {th['back_to_back_p99_us']:.1f} us): the lowest p99 ratio "
            "wins among those that wake no later than twice the configured wait's lateness "
            "p99 plus 20 us, a tie within 5 % goes to the cheaper in CPU. Chosen: "
            f"**{th['chosen']}** "
            "(the `tuned` rows above: " + ", ".join(f"`{k} = {v}`" for k, v in th["loop"].items())
            + "). CPU: the control thread's CPU time over the wall time (1.00: a core).", "",
            *md_table(["candidate", "[loop] keys", "cycle p50 / p99 / max", "p99 / back to back",
                       "lateness p99", "CPU cores", "faults"],
                      ([c["name"], ", ".join(f"{k} = {v}" for k, v in c["loop"].items()) or
                        "(the configuration's)", _pct3(c["cycle_us"]),
                        _f(c["ratio_p99_to_back_to_back"], ".2f"),
                        _f(_get(c, "lateness_us", "p99")), _f(c["cpu_cores"], ".2f"),
                        len(c["faults"])] for c in th["candidates"])), ""]


def render_markdown(r: dict[str, Any], analysis: str | None = None) -> str:
    """``BENCHMARKS.md`` from a (JSON-safe) result document."""
    m = r["machine"]
    L: list[str] = ["# Benchmarks", ""]
    L += [f"Produced by `{r.get('command', 'python -m tools.bench')}` ({r.get('plan')} plan) "
          f"on {m.get('date')}, commit {m.get('git_commit')}; the run took "
          f"{_f(r.get('elapsed_s', 0) / 60, '.1f')} min. Rerun it to refresh every table below "
          "(`--json PATH` also writes the numbers; the analysis section is kept).", "",
          "| machine | |", "|---|---|",
          f"| CPU | {m.get('cpu')} ({m.get('cores')} cores, hypervisor {m.get('hypervisor')}) |",
          f"| kernel | {m.get('kernel')} |", f"| Python | {m.get('python')} |",
          f"| libraries | {', '.join(f'{k} {v}' for k, v in m.get('versions', {}).items() if v)} |",
          f"| cyclictest | {m.get('cyclictest')} |",
          f"| load average (1/5/15 min) | start {_rounds(m.get('loadavg_start'), '.2f')}; "
          f"end {_rounds(m.get('loadavg_end'), '.2f')} |",
          f"| note | {m.get('shared')}: treat single numbers as samples, compare within a "
          "table (same run, interleaved) rather than across runs |", ""]
    bf = r.get("before") or {}
    was = {t["key"]: t["value_text"] for t in bf.get("targets", [])}
    label = f"before ({bf.get('commit')})" if bf else "before"
    L += ["## Targets", "", (f"Before: the {bf.get('plan')} run at commit {bf.get('commit')} "
          f"({bf.get('date')}, {bf.get('cpu')}), judged by this code; after: this run."
                             if bf else "No earlier run given (`--before PATH`)."), "",
          *md_table(["target", label, "after (this run)", "met", "by how much"],
                    ([t["target"], was.get(t.get("key", ""), "-"), t["value_text"],
                      {True: "yes", False: "no"}.get(t["met"], "-"), t["margin"] or "-"]
                     for t in r.get("targets", [])))]
    L += ["", analysis or f"{BEGIN}\n{END}", ""]

    # 1. QP solvers
    q = r.get("qp")
    if q:
        s = r.get("qp_sequence", {})
        L += ["## 1. QP solvers, same problems", "",
              f"{s.get('qps')} QPs ({s.get('n_variables')} variables, {s.get('n_rows')} rows "
              "plus the box) recorded from closed-loop virtual-time runs of the daemon at 200 Hz "
              "(0.85 V steps and reversals, 0.01 V sensor noise, tight output limits, a narrowed "
              f"input range; {s.get('recorded_with', 'the default configuration')}), replayed in "
              "order through each solver, "
              f"{s.get('rounds')} rounds, solvers interleaved (fresh setup each round). "
              "QPs whose optimum has an active constraint: "
              + ", ".join(f"{k} {v}" for k, v in (s.get("active") or {}).items()) + ". "
              f"Reference: certified exact optimum ({s.get('unverified_references')} QPs could "
              "not be certified). Times: update + solve from Python, collector off.", "",
              *md_table(["solver", "median us", "p99 us", "max us", "median / maglev_rt per round",
                       "iterations (median)", "max error V", "max violation V", "failures",
                       "note"],
                      ([name, _f(v["median_us"]), _f(v["p99_us"]), _f(v["max_us"]),
                        _rounds(v.get("ratio_to_maglev_rt_per_round")),
                        _f(v["iters_median"], ".0f"), _f(v["max_err"], ".1e"),
                        _f(v["max_violation"], ".1e"), v.get("failures"), v.get("note") or ""]
                       for name, v in q.items()))]
        paths = s.get("maglev_rt_paths")
        if paths:
            L += ["", "maglev_rt by path (first round): " + "; ".join(
                f"{k}: {p['count']} QPs, median {p['median_us']:.1f} us, p99 {p['p99_us']:.1f} us"
                for k, p in paths.items())]
        cw = s.get("maglev_rt_cache_warm")
        if cw:
            L += ["", "maglev_rt with its factor cache warm (the same sequence a second time "
                  "with the same solver, as in a daemon that has run a while; daqp's times "
                  f"of the same rounds): median {cw['median_us']:.1f} us "
                  f"({cw['median_ratio_to_daqp']:.2f}x daqp), p99 {cw['p99_us']:.1f} us "
                  f"({cw['p99_ratio_to_daqp']:.2f}x daqp), max {cw['max_us']:.0f} us; paths "
                  + ", ".join(f"{k} {v}" for k, v in cw["paths"].items()) + "."]
        if r.get("skipped_solvers"):
            L += ["", f"Skipped: {r['skipped_solvers']}"]
        L += ["", *peers(r), ""]

    # 2. where a cycle goes
    loop = r.get("loop")
    if loop:
        L += ["## 2. Where a cycle goes", "",
              "Running cycles of the daemon's default strategy (sleep-spin), p50 / p99 / max in "
              "us: inside the real-time loop, and the same cycles back to back on the virtual "
              "clock (warm caches). `limits` is timed alone (a scalar clamp); in the loop it is "
              "inside `write`. `telemetry push`: 0: the control thread makes no telemetry call "
              "(a drain thread copies the rows the loop writes into the stats ring anyway, a "
              "child process makes the Rerun calls); the cost that remains is indirect (GIL, "
              "the 2 cores) and shows as the difference between the 'sleep-spin' and "
              "'sleep-spin-no-telemetry' rows of section 3.", ""]
        for rate in loop:
            ss = loop[rate].get("sleep-spin") or {}
            lp, bb = ss.get("stages_us") or {}, _get(r, "back_to_back", rate) or {}
            bs = bb.get("stages_us", {})
            L += [f"**{rate}** (real time: {ss.get('seconds')} s; "
                  f"back to back: {bb.get('cycles')} cycles)", "",
                  *md_table(["stage", "in the loop", "back to back"], [
                      *([label, _pct3(lp.get(k)), _pct3(bs.get(k))] for k, label in (
                          ("read_us", "read"), ("estimate_us", "estimate"),
                          ("control_us", "control (QP included)"), ("qp_us", "  of which QP"),
                          ("write_us", "limits + write"), ("compute_us", "total"))),
                      ["limits alone (mean)", "-", _f(bb.get("limits_us_mean"), ".2f")],
                      ["telemetry push", 0, "-"],
                      ["wake lateness", _pct3(ss.get("lateness_us")), "-"]]), ""]

    # 3. floor
    if loop:
        L += ["## 3. Against the machine's floor", "",
              "Wake lateness (us, p50 / p99 / max) of each wake strategy and of cyclictest at "
              "the same period, interleaved in rounds; ratio = loop p99 / cyclictest p99 in the "
              "same round. The loop runs as `maglev-rt run` does by default (timer slack 1 ns, gc "
              "frozen, `loop.sched_fifo = \"auto\"`: SCHED_FIFO 50 where permitted) unless "
              "marked +fifo (`sched_fifo = true`) or +other (`false`: the normal scheduler, "
              "the default before issue 13); -one-sleep: `loop.sleep_slice_s = 0` (each wait "
              "one sleep instead of slices of 0.1 ms: the default before they came); +daqp: "
              "`controller.solver = \"daqp\"`, `warm_start = false`; every loop row runs the "
              "telemetry writer (drain thread and child process, file sink) except "
              "no-telemetry. A session that faults lands and stops; a fresh one then fills the "
              "rest of the time (faults column). Late past the next period: cycles after which "
              "the loop skipped at least one period.", ""]
        for rate, strat in loop.items():
            ct = _get(r, "cyclictest", rate) or {}
            cts = [(c, first) for c, first in ((ct, "1"), (ct.get("sched_other"), "-")) if c]
            L += [f"**{rate}**", "", *md_table(
                ["alternative", "seconds", "lateness p50 / p99 / max",
                 "p99 / cyclictest p99, per round", "cycle compute p99",
                 "late past next period / cycles", "faults"],
                [*([f"cyclictest ({c.get('policy')})", _f(c.get("seconds"), "g"),
                    _pct3(c, ".0f"), first, "-", f"{c.get('late_past_period', '-')} / "
                    f"{c.get('cycles')} (wakes > 1 period late)", "-"] for c, first in cts),
                 *([f"loop {name}", _f(e.get("seconds"), "g"), _pct3(e["lateness_us"]),
                    _rounds(e.get("ratio_p99_to_cyclictest_per_round")),
                    _f(e["cycle_us"]["p99"]), f"{e['late_past_period']} / {e['cycles']}",
                    len(e.get("faults") or [])] for name, e in strat.items())])]
            if ct:
                L += ["", f"cyclictest command: `{ct.get('cmd')}`"]
            L.append("")
        L += like_for_like(r)
        L += tuned_wait(r)

    # 4. scaling
    sc = r.get("scaling")
    if sc:
        names = [k for k in sc[0] if isinstance(sc[0][k], dict)]
        L += ["## 4. Scaling", "",
              "Controller step (gradient, bounds and QP) at 200 Hz, median us / max error V "
              "of the applied moves and slack against the certified optimum, for each solver "
              "plugged into the same controller and fed the same recorded inputs. Every "
              "column but the last uses the daemon's default conditioned formulation "
              "(`controller.prediction = \"conditioned\"`: the unstable mode's scaled "
              "amplitude at the end of the control horizon replaces the last move, "
              "`maglev_rt/control/mpc.py:conditioned_prediction`); `maglev_rt_plain` is the "
              "daemon's solver on the plain one (the moves as variables, as at a85120e). "
              "cond(H): the QP Hessian's condition number, plain -> conditioned. osqp and "
              "cvxpy are not run at N = 200 (20-200 ms a step there; both fail from N = 10).", "",
              *md_table(["N", "M", "QPs", "cond(H)", *names], (
                  [p["N"], p["M"], p["qps"], (f"{_f(p['cond_H_plain'], '.0e')} -> "
                                              if "cond_H_plain" in p else "")
                   + _f(p["cond_H"], ".0e"),
                   *("not run" if (v := p.get(n)) is None else
                     f"{_f(v['median_us'])} / {_f(v['max_err'], '.0e')}"
                     + (f", {v['failures']} failed" if v.get("failures") else "")
                     for n in names)] for p in sc))]
        lim = r.get("scaling_first_inaccurate_N", {})
        L += ["", "First N (per M) where a solver's error exceeds 1e-6 V or a solve fails "
              "(none: accurate over the whole grid): " + "; ".join(
                  f"{k}: " + ", ".join(f"M={m}: {v if v is not None else 'none'}"
                                       for m, v in d.items()) for k, d in lim.items()), ""]

    # 5. allocation and sim speed
    a = r.get("alloc")
    if a or r.get("sim_speed_x_realtime") is not None:
        L += ["## 5. Allocation and simulation speed", ""]
        if a:
            L += [f"- Allocation (tracemalloc, {a['cycles']} steady-state cycles at 200 Hz): each "
                  f"cycle's traced peak above its start is {a['bytes_per_cycle']:.0f} B on average "
                  f"(max {a['max_bytes_in_a_cycle']:.0f} B; {a['cycles_allocating']} of "
                  f"{a['cycles']} cycles allocate), all freed within the cycle: "
                  f"{a['net_bytes_per_cycle']:.2f} B per cycle kept. The peak is a lower bound on "
                  "what a cycle allocates."]
            (sb, sa), (hb, ha) = a["factor_cache_sets"], a["factor_cache_sets_second_half"]
            seen = ", ".join(f"{n} after {c:,}" for c, n in a["factor_cache_sets_during_warmup"])
            L += [f"- Of what was kept, {a['net_bytes_per_cycle_factor_cache']:.2f} B per cycle "
                  "is the warm start's factor cache (active sets met for the first time: "
                  f"{sb} -> {sa} sets over the traced cycles; the cache is bounded by "
                  "`WarmStartSolver.cache_size`, 1024 sets, oldest evicted) and "
                  f"{a['net_bytes_per_cycle_other']:.2f} B per cycle everything else.",
                  f"- The second half of the traced cycles alone kept "
                  f"{a['net_bytes_per_cycle_second_half']:.2f} B per cycle, with {ha - hb} "
                  f"new active set{'' if ha - hb == 1 else 's'} in the factor cache: what "
                  "was kept once (an int in an attribute, allocated in the trace in place of one "
                  "from before it) does not show there." + (
                      f" A cache entry costs {a['factor_cache_bytes_per_set']:.0f} B (traced "
                      "growth per new set), so the cache is bounded at about "
                      f"{a['factor_cache_bound_bytes'] / 1e6:.1f} MB (`cache_size` entries)."
                      if sa > sb else " No set was met in the traced cycles, so a set's cost is "
                      "not measured here."),
                  "- Steady state is the factor cache having met the profile's active sets, "
                  f"as far as the warm-up shows: it held {seen} warm-up cycles (of "
                  f"{a['warmup_cycles']:,}, {a['warmup_cycles'] / 200:.0f} s at 200 Hz); the "
                  "target is judged on the second half of the traced cycles (what grows shows "
                  f"there) and on the whole window keeping at most {ONCE_KEPT_BYTES} B (values "
                  "kept once, such as an attribute's int replaced during the trace)."]
        sp = r.get("sim_speed")
        if sp:
            L.append(f"- Virtual-clock simulation of the default configuration (`config.toml`, "
                     f"200 Hz): {sp['simulated_s']:.0f} s simulated in {sp['wall_s']:.2f} s = "
                     f"{sp['sim_speed_x_realtime']:.0f}x real time (this is "
                     "`sim_speed_x_realtime`" + (
                         f", the median of {len(sp['runs_x_realtime'])} runs: "
                         + ", ".join(f"{x:.0f}x" for x in sp["runs_x_realtime"])
                         if sp.get("runs_x_realtime") else "") + ").")
        for rate, bb in (r.get("back_to_back") or {}).items():
            L.append(f"- The benchmark's harder configuration at {rate} (section 2's back-to-back "
                     f"run): {bb['simulated_s']:.0f} s simulated in {bb['wall_s']:.2f} s = "
                     f"{bb['sim_speed_x_realtime']:.0f}x real time.")
        L.append("")

    prof = r.get("profiles") or {}
    if prof:
        L += ["## Profiles", "", "cProfile, functions by own time (cProfile's own overhead "
              "inflates small Python functions; read the shares, not the absolute times).", ""]
        for name, rows in prof.items():
            L += [f"**{name}**", "", *md_table(
                ["function", "share", "calls", "own us per call"],
                ([f"`{x['function']}`", f"{x['share'] * 100:.1f} %", x["calls"],
                  f"{x['own_us_per_call']:.2f}"] for x in rows)), ""]
    return "\n".join(L).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.bench_report``: judge and render a saved run."""
    import argparse
    import json

    ap = argparse.ArgumentParser(
        prog="python -m tools.bench_report",
        description="Judge the targets of a saved tools.bench run (its --json) with this "
        "code and render BENCHMARKS.md from it (the analysis between the markers of an "
        "existing --out file is kept); prints the targets.",
        epilog="example: python -m tools.bench_report after.json --before before.json "
        "--out BENCHMARKS.md")
    ap.add_argument("result", help="the run's JSON (python -m tools.bench --json PATH)")
    ap.add_argument("--before", metavar="PATH", help="an earlier run's JSON: the 'before' "
                    "column")
    ap.add_argument("--out", metavar="PATH", help="write the report here")
    a = ap.parse_args(argv)
    r = json.loads(Path(a.result).read_text())
    r["targets"] = evaluate_targets(r)
    if a.before:
        r["before"] = before_summary(json.loads(Path(a.before).read_text()))
    if a.out:
        Path(a.out).write_text(render_markdown(r, keep_analysis(Path(a.out))))
    for t in r["targets"]:
        print(f"{'MET ' if t['met'] else 'MISS' if t['met'] is False else 'n/a '} "
              f"{t['target']}: {t['value_text']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
