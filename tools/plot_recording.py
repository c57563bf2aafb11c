"""Plot a maglev_rt recording: ``python -m tools.plot_recording RUN.rrd --out DIR``.

Reads the ``.rrd`` back with :func:`maglev_rt.services.recording.read_recording` (entity
paths in :mod:`maglev_rt.services.telemetry_writer`) and writes PNGs with matplotlib (Agg):
``gap.png`` (gap vs reference), ``coil.png`` (coil voltage commanded vs applied, with the limits),
``timing.png`` (wake lateness, cycle compute, QP time), ``solver.png`` (QP path,
iterations, deadline reasons, slack), plus ``events.txt`` (the text log).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from maglev_rt.services.recording import (  # noqa: F401 - re-exported for the tests
    Recording,
    RecordingError,
    Series,
    read_recording,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def _ax_series(ax: Axes, rec: Recording, ent: str, label: str | list[str],
               **kw: Any) -> None:
    s = rec.series.get(ent)
    if s is None:
        return
    labels = [label] if isinstance(label, str) else label
    for k in range(s.values.shape[1]):
        ax.plot(s.t_s, s.values[:, k], label=labels[min(k, len(labels) - 1)], **kw)


def plot_recording(rec: Recording, out_dir: str | Path) -> list[Path]:
    """Write the PNGs and ``events.txt`` into ``out_dir``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []

    def save(fig: Figure, name: str) -> None:
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

    fig, ax = plt.subplots(figsize=(10, 4))
    _ax_series(ax, rec, "/plot/y", "y (gap sensor)", lw=1.0)
    _ax_series(ax, rec, "/plot/r", "r (reference)", lw=1.0, ls="--")
    ax.set(xlabel="t, s", ylabel="V", title="Gap vs reference")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    save(fig, "gap.png")

    fig, ax = plt.subplots(figsize=(10, 4))
    _ax_series(ax, rec, "/plot/u_cmd", "u commanded", lw=1.0)
    _ax_series(ax, rec, "/plot/u", "u applied", lw=1.0)
    _ax_series(ax, rec, "/plot/u_limits", ["u_min", "u_max"], lw=0.8, color="0.5", ls=":")
    ax.set(xlabel="t, s", ylabel="V", title="Coil voltage")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    save(fig, "coil.png")

    fig, ax = plt.subplots(figsize=(10, 4))
    _ax_series(ax, rec, "/timing/lateness_us", "wake lateness", lw=0.8)
    _ax_series(ax, rec, "/timing/compute_us", "cycle compute", lw=0.8)
    _ax_series(ax, rec, "/timing/qp_us", "QP solve", lw=0.8)
    ax.set(xlabel="t, s", ylabel="us", title="Timing")
    if any(e in rec.series and np.nanmax(rec.series[e].values, initial=0.0) > 0
           for e in ("/timing/lateness_us", "/timing/compute_us")):
        ax.set_yscale("symlog", linthresh=10.0)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    save(fig, "timing.png")

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    _ax_series(a1, rec, "/qp/path", "path (0 warm, 1 full, 2 fallback, 3 unconstr.)",
               ls="", marker=".", ms=2)
    _ax_series(a1, rec, "/qp/iters", "iterations", ls="", marker=".", ms=2)
    _ax_series(a1, rec, "/qp/miss", "deadline reason", ls="", marker="x", ms=3)
    a1.set(ylabel="code / count", title="Solver")
    a1.legend(loc="best")
    a1.grid(alpha=0.3)
    _ax_series(a2, rec, "/qp/slack_v", "output slack", lw=0.8)
    a2.set(xlabel="t, s", ylabel="V")
    a2.legend(loc="best")
    a2.grid(alpha=0.3)
    save(fig, "solver.png")

    ev = out / "events.txt"
    ev.write_text("".join(f"{t:9.3f} s  cycle {c:7d}  {lv:<5} {txt}\n"
                          for t, c, lv, txt in rec.events))
    files.append(ev)
    return files


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: read ``RUN.rrd``, write the plots, print their paths."""
    p = argparse.ArgumentParser(prog="python -m tools.plot_recording",
                                description="PNG plots of a maglev_rt Rerun recording.")
    p.add_argument("rrd", metavar="RUN.rrd")
    p.add_argument("--out", metavar="DIR", default="plots", help="output folder (default "
                   "./plots)")
    a = p.parse_args(list(argv) if argv is not None else None)
    try:
        rec = read_recording(a.rrd)
    except RecordingError as e:
        print(f"plot_recording: {e}", file=sys.stderr)
        return 2
    if not rec.series:
        print(f"plot_recording: {a.rrd}: no maglev_rt series in it", file=sys.stderr)
        return 1
    for f in plot_recording(rec, a.out):
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
