"""Control-thread cost of telemetry: the same run without it and with each writer mode.

``python -m tools.bench_telemetry --clock real --duration 4 --repeats 6`` prints the medians
quoted in docs/measurements.md as JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.rt import realtime_knobs
from maglev_rt.runtime.session import build_session
from maglev_rt.runtime.stats import percentiles
from maglev_rt.services.telemetry import Telemetry, free_port


def benchmark_control_cost(duration_s: float = 10.0, repeats: int = 3, clock: str = "virtual",
                           modes: Sequence[str] = ("off", "process", "thread"),
                           cfg: Any = None) -> dict[str, Any]:
    """Control-thread cost of telemetry: the same run without it and with each mode.

    Runs alternate between the modes, ``repeats`` times each; with telemetry the writer
    records to a temporary ``.rrd`` and serves the live view on a free loopback port.

    Parameters
    ----------
    duration_s : simulated (virtual clock) or wall (real clock) seconds per run.
    repeats : runs per mode.
    clock : ``"real"`` (the 200 Hz loop: the cost shows in wake lateness and cycle time) or
        ``"virtual"`` (the loop as fast as it goes: ~100x more rows per second than at
        200 Hz, a stress test of the writer rather than a picture of the rig).
    modes : ``"off"`` and/or :data:`MODES`.
    cfg : configuration (default: the built-in defaults).

    Returns
    -------
    mode -> medians over the runs of: per-run median and p99 of ``compute_us`` and
    ``lateness_us``, max lateness, wall us per cycle, dropped rows.
    """
    cfg = cfg or Config()
    out: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    for _ in range(repeats):
        for mode in modes:
            s = build_session(cfg, clock, duration_s, open_device=False)  # run() opens it
            with tempfile.TemporaryDirectory() as d:
                tel = None if mode == "off" else Telemetry(
                    s, record_path=Path(d) / "bench.rrd", grpc=True, grpc_port=free_port(),
                    connect_url="", mode=mode,
                    ring_capacity=max(4096, s.stats.capacity - 1)).start()
                with realtime_knobs(cfg.loop) if clock == "real" else contextlib.nullcontext():
                    s.run()
                summ = tel.close() if tel is not None else {}
            comp, late = (percentiles(s.stats.retained(k)) for k in ("compute_us", "lateness_us"))
            out[mode].append({
                "cycles": float(s.stats.count), "compute_us_p50": comp["p50"],
                "compute_us_p99": comp["p99"], "lateness_us_p50": late["p50"],
                "lateness_us_p99": late["p99"], "lateness_us_max": late["max"],
                "wall_us_per_cycle": s.wall_s / max(s.stats.count, 1) * 1e6,
                "dropped_rows": float(summ.get("dropped_rows", 0)),
            })
    res: dict[str, Any] = {m: {k: round(float(np.median([r[k] for r in runs])), 2)
                               for k in runs[0]} for m, runs in out.items()}
    res.update(clock=clock, duration_s=duration_s, repeats=repeats)
    return res


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tools.bench_telemetry``: print :func:`benchmark_control_cost` as JSON."""
    p = argparse.ArgumentParser(prog="python -m tools.bench_telemetry",
                                description="Control-thread cost of telemetry (off vs on).")
    p.add_argument("--clock", choices=("virtual", "real"), default="real")
    p.add_argument("--duration", type=float, default=10.0, metavar="S")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--modes", default="off,process,thread")
    p.add_argument("--sched-fifo", action="store_true",
                   help="run the control thread under SCHED_FIFO (loop.sched_fifo = true)")
    a = p.parse_args(list(argv) if argv is not None else None)
    cfg = with_overrides(Config(), {"loop.sched_fifo": True} if a.sched_fifo else {})
    res = benchmark_control_cost(a.duration, a.repeats, a.clock,
                                 [m for m in a.modes.split(",") if m], cfg)
    res["sched_fifo"] = a.sched_fifo
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
