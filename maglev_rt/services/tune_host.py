"""``maglev-rt tune-host``: choose the loop's wait on this host from measurement.

A CPU that idles comes back slow (a virtual machine's host deschedules an idle vCPU, bare
metal enters a deep idle state), so a cycle right after the wait can take several times
its back-to-back time; which wait avoids it depends on the host (issue 28: 0.1 ms slices
suited an Intel KVM guest, not an AMD one). This command tries waits side by side and
picks the one whose in-loop cycle p99 is closest to the same cycles' back-to-back p99:

- each candidate is a set of ``[loop]`` keys (``sleep_slice_s``, ``spin_s``, ``wake``,
  ``cpu_dma_latency_us``) over the configuration given;
- each runs the daemon's own loop (:func:`~maglev_rt.runtime.session.build_session`) on the
  real clock against the simulated rig (never a real rig: this measures the host), with
  the real-time knobs of ``maglev-rt run``, candidates interleaved in rounds, so the
  machine's load falls on all alike;
- the score is ``p99(cycle compute in the loop) / p99(back to back)`` (the same
  configuration on the virtual clock); its CPU cost is the control thread's CPU time over
  the wall time (1.0: a whole core busy), reported beside it;
- a candidate whose wake lateness p99 is over twice the configured wait's (plus 20 us) is
  out (a spin in Python that holds the GIL most of the period lets the service threads
  take it and wakes late);
- the lowest score wins (a tie within 5 % goes to the cheaper in CPU); its ``[loop]``
  keys are printed and written with ``--snippet`` for the daemon's config.toml, where the
  run summary's ``wait`` then shows them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from maglev_rt.config import Config, ConfigError, load_config, with_overrides
from maglev_rt.runtime.rt import realtime_knobs
from maglev_rt.runtime.session import build_session
from maglev_rt.runtime.stats import percentiles
from maglev_rt.runtime.supervisor import RUNNING

#: The ``[loop]`` keys a candidate sets.
WAIT_KEYS = ("wake", "sleep_slice_s", "spin_s", "cpu_dma_latency_us")


def candidates(period_s: float) -> list[tuple[str, dict[str, Any]]]:
    """The waits tried: the configuration's own, slice lengths, longer spins up to a full
    spin (the loop never sleeps), and ``cpu_dma_latency`` held at 0, alone and combined."""
    full = max(0.0, period_s - 1e-4)  # spin_s < period_s: the sleep ends as the cycle does
    return [
        ("configured", {}),
        ("one-sleep", {"sleep_slice_s": 0.0}),
        ("slice-50us", {"sleep_slice_s": 5e-5}),
        ("slice-200us", {"sleep_slice_s": 2e-4}),
        ("spin-1ms", {"spin_s": min(1e-3, full)}),
        ("full-spin", {"spin_s": full}),
        ("dma0", {"cpu_dma_latency_us": 0}),
        ("dma0-one-sleep", {"cpu_dma_latency_us": 0, "sleep_slice_s": 0.0}),
    ]


@dataclass
class Trial:
    """One candidate's runs, pooled over the rounds."""

    name: str
    keys: dict[str, Any]
    compute_us: list[np.ndarray] = field(default_factory=list)
    lateness_us: list[np.ndarray] = field(default_factory=list)
    cpu_s: float = 0.0
    wall_s: float = 0.0
    faults: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def figures(self, b2b_p99_us: float) -> dict[str, Any]:
        """p50/p99 of the cycle, its ratio to back to back's p99, the CPU cost."""
        c = percentiles(np.concatenate(self.compute_us)) if self.compute_us else None
        late = percentiles(np.concatenate(self.lateness_us)) if self.lateness_us else None
        return {"name": self.name, "loop": self.keys, "cycle_us": c, "lateness_us": late,
                "ratio_p99_to_back_to_back": (c["p99"] / b2b_p99_us if c and b2b_p99_us > 0
                                              else math.inf),
                "cpu_cores": self.cpu_s / self.wall_s if self.wall_s > 0 else math.nan,
                "faults": self.faults, "warnings": self.warnings}


def run_once(cfg: Config, seconds: float, trial: Trial) -> None:
    """One real-clock session of ``seconds`` into ``trial`` (RUNNING cycles' compute)."""
    s = build_session(cfg, "real", seconds)
    try:
        with realtime_knobs(cfg.loop) as warns:
            cpu0, t0 = time.thread_time(), time.monotonic()
            s.run()  # the loop runs on this thread: its CPU time is the wait's cost
            trial.cpu_s += time.thread_time() - cpu0
            trial.wall_s += time.monotonic() - t0
    finally:
        s.device.close()
    trial.warnings += [w for w in warns if w not in trial.warnings]
    st = s.stats
    trial.compute_us.append(st.retained("compute_us")[st.retained("state") == RUNNING])
    trial.lateness_us.append(st.retained("lateness_us")[1:])  # the first: "now"
    if s.supervisor.fault_reason:
        trial.faults.append(s.supervisor.fault_reason)


def back_to_back(cfg: Config, seconds: float, trial: Trial) -> None:
    """The RUNNING cycles' compute on the virtual clock (the same cycles with no wait between
    them) for about ``seconds`` of wall time, into ``trial``."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        s = build_session(cfg, "virtual", 20.0)
        try:
            s.run()
        finally:
            s.device.close()
        st = s.stats
        trial.compute_us.append(st.retained("compute_us")[st.retained("state") == RUNNING])


def late_ok(row: dict[str, Any], ref: dict[str, Any] | None) -> bool:
    """The candidate wakes no later than the reference (the configured wait) allows: its
    lateness p99 at most twice the reference's plus 20 us (a spin in Python that holds the
    GIL for most of the period lets the service threads take it and wakes late)."""
    if ref is None or not ref.get("lateness_us") or not row.get("lateness_us"):
        return True
    lim = ref["lateness_us"]["p99"]
    return bool(row["lateness_us"]["p99"] <= max(2.0 * lim, lim + 20.0))


def choose(rows: list[dict[str, Any]], tie: float) -> dict[str, Any]:
    """The lowest ratio without a fault and with a lateness :func:`late_ok` against the
    configured wait's; among those within ``tie`` of it, the cheapest in CPU."""
    ref = next((r for r in rows if r["name"] == "configured"), None)
    ok = [r for r in rows if not r["faults"] and math.isfinite(r["ratio_p99_to_back_to_back"])
          and late_ok(r, ref)]
    if not ok:
        raise RuntimeError("every candidate faulted, ran no cycle or woke late: see the table")
    best = min(r["ratio_p99_to_back_to_back"] for r in ok)
    near = [r for r in ok if r["ratio_p99_to_back_to_back"] <= best * (1.0 + tie)]
    return min(near, key=lambda r: (r["cpu_cores"], r["ratio_p99_to_back_to_back"]))


def tune_host(cfg: Config, seconds: float, rounds: int, tie: float = 0.05,
              only: list[str] | None = None) -> dict[str, Any]:
    """Measure every candidate (``seconds`` of wall time each per round, ``rounds`` rounds,
    rotated so each leads one) and choose; the JSON document of ``--json``."""
    cfg = with_overrides(cfg, {"hal.backend": "sim"})  # the host, never a rig
    trials = [Trial(n, k) for n, k in candidates(cfg.loop.period_s)
              if only is None or n in only]
    b2b = Trial("back to back", {})
    order = [b2b, *trials]
    for r in range(rounds):
        k = r % len(order)
        for t in order[k:] + order[:k]:
            print(f"maglev-rt tune-host: round {r + 1}/{rounds}: {t.name}", file=sys.stderr)
            if t is b2b:
                back_to_back(cfg, seconds / 4, t)  # a quarter: it runs far more cycles
            else:
                run_once(with_overrides(cfg, {f"loop.{key}": v for key, v in t.keys.items()}),
                         seconds, t)
    b2b_p99 = percentiles(np.concatenate(b2b.compute_us))["p99"]
    rows = [t.figures(b2b_p99) for t in trials]
    best = choose(rows, tie)
    chosen = {k: getattr(with_overrides(cfg, {f"loop.{key}": v for key, v in best["loop"]
                                              .items()}).loop, k) for k in WAIT_KEYS}
    return {"back_to_back_p99_us": b2b_p99, "candidates": rows, "chosen": best["name"],
            "loop": chosen, "seconds": seconds, "rounds": rounds}


def snippet(doc: dict[str, Any]) -> str:
    """The chosen wait as a ``[loop]`` table for config.toml."""
    lines = [f"# maglev-rt tune-host {time.strftime('%Y-%m-%d')}: \"{doc['chosen']}\", cycle p99 "
             f"{_ratio(doc)} of back to back's {doc['back_to_back_p99_us']:.1f} us", "[loop]"]
    for k, v in doc["loop"].items():
        lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"


def write_keys(path: str, keys: dict[str, Any]) -> None:
    """Set ``keys`` in the ``[loop]`` table of the TOML file ``path`` in place: an existing
    ``key = ...`` line is replaced, a missing key goes right after the table's header (a
    missing table is appended); every other line is kept. The result must load."""
    with open(path) as f:
        lines = f.read().splitlines()
    table_at = next((i for i, ln in enumerate(lines) if ln.strip() == "[loop]"), None)
    if table_at is None:
        lines += ["", "[loop]"]
        table_at = len(lines) - 1
    end = next((i for i in range(table_at + 1, len(lines))
                if lines[i].lstrip().startswith("[")), len(lines))
    for key, value in keys.items():
        text = f"{key} = {json.dumps(value)}"
        at = next((i for i in range(table_at + 1, end)
                   if lines[i].split("=")[0].strip() == key and "=" in lines[i]), None)
        if at is None:
            lines.insert(table_at + 1, text)
            end += 1
        else:
            lines[at] = text
    new = "\n".join(lines) + "\n"
    load_config_text(new, path)
    with open(path, "w") as f:
        f.write(new)


def load_config_text(text: str, source: str) -> Config:
    """``text`` parsed and validated as a configuration (ConfigError otherwise)."""
    import tomllib

    from maglev_rt.config.load import parse_config

    return parse_config(tomllib.loads(text), source)


def _ratio(doc: dict[str, Any]) -> str:
    row = next(r for r in doc["candidates"] if r["name"] == doc["chosen"])
    return f"{row['ratio_p99_to_back_to_back']:.2f}x"


def table(doc: dict[str, Any]) -> str:
    """The candidates, one line each, the chosen one marked."""
    out = [f"back to back cycle p99 {doc['back_to_back_p99_us']:.1f} us; {doc['rounds']} "
           f"rounds of {doc['seconds']:g} s each",
           f"  {'candidate':18s} {'cycle p50':>9} {'p99':>8} {'p99/b2b':>8} {'late p99':>9} "
           f"{'CPU':>6}  faults"]
    for r in doc["candidates"]:
        c = r["cycle_us"] or {"p50": math.nan, "p99": math.nan}
        late = (r.get("lateness_us") or {"p99": math.nan})["p99"]
        mark = "*" if r["name"] == doc["chosen"] else " "
        out.append(f"{mark} {r['name']:18s} {c['p50']:9.1f} {c['p99']:8.1f} "
                   f"{r['ratio_p99_to_back_to_back']:7.2f}x {late:9.1f} "
                   f"{100 * r['cpu_cores']:5.0f}%  {len(r['faults'])}")
    out.append("CPU: the control thread's CPU time over the wall time (100%: a whole core)")
    return "\n".join(out)


def cmd_tune_host(args: argparse.Namespace) -> int:
    """``maglev-rt tune-host``; exit 2 on bad arguments or configuration."""
    problems = []
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        problems.append(f"--seconds {args.seconds}: must be a finite number > 0")
    if args.rounds < 1:
        problems.append(f"--rounds {args.rounds}: must be >= 1")
    names = [n for n, _ in candidates(0.005)]
    problems += [f"--only {n!r}: not a candidate (one of {', '.join(names)})"
                 for n in args.only or [] if n not in names]
    cfg = None
    try:
        cfg = load_config(args.config or ("config.toml" if os.path.exists("config.toml")
                                          else None))
    except ConfigError as e:
        problems.append(str(e))
    if problems or cfg is None:
        for p in problems:
            print(f"maglev-rt tune-host: {p}", file=sys.stderr)
        return 2
    doc = tune_host(cfg, args.seconds, args.rounds, only=args.only)
    print(table(doc))
    print(snippet(doc), end="")
    if args.write:
        write_keys(args.write, doc["loop"])
        print(f"maglev-rt tune-host: set the [loop] wait keys in {args.write}")
    if args.snippet:
        with open(args.snippet, "w") as f:
            f.write(snippet(doc))
        print(f"maglev-rt tune-host: wrote {args.snippet} (merge its [loop] keys into the "
              "daemon's config.toml)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=2, default=float)
    return 0


def add_tune_host_parser(sub: Any) -> None:
    """Register ``maglev-rt tune-host``."""
    p = sub.add_parser(
        "tune-host", help="choose the loop's wait (slices, spin, cpu_dma_latency) on this host",
        description="Run the daemon's loop on the real clock against the simulated rig with "
        "each candidate wait (slice lengths, a longer and a full spin, cpu_dma_latency held "
        "at 0), interleaved in rounds, and choose the one whose cycle p99 is closest to the "
        "same cycles back to back (virtual clock); print the table (with each wait's CPU "
        "cost) and the chosen [loop] keys. Takes about candidates x rounds x --seconds; run "
        "it on an idle machine.",
        epilog="example: maglev-rt tune-host --rounds 3 --seconds 5 --snippet wait.toml")
    p.add_argument("--config", metavar="PATH", help="configuration (default: ./config.toml "
                   "if present, else the built-in defaults); its [hal] is replaced by the "
                   "simulated rig")
    p.add_argument("--seconds", type=float, default=3.0, metavar="S",
                   help="wall time per candidate per round (default 3)")
    p.add_argument("--rounds", type=int, default=3, help="rounds (default 3)")
    p.add_argument("--only", nargs="+", metavar="NAME", help="only these candidates ("
                   + ", ".join(n for n, _ in candidates(0.005)) + ")")
    p.add_argument("--snippet", metavar="OUT.toml", help="write the chosen [loop] keys")
    p.add_argument("--write", metavar="CONFIG.toml", help="set the chosen keys in this "
                   "configuration file's [loop] table in place (the rest of it untouched)")
    p.add_argument("--json", metavar="PATH", help="write every candidate's figures as JSON")
    p.set_defaults(main=cmd_tune_host)
