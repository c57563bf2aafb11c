"""Plot a maglev_rt recording: ``python -m tools.plot_recording RUN.rrd [...] --out DIR``
(what it draws: README, "Plots").

Reads the ``.rrd`` (any file of a numbered run names the whole run) with
:func:`maglev_rt.services.recording.read_recording` and writes the ``gap``, ``coil``,
``timing`` and ``solver`` figures with matplotlib (Agg) and ``events.txt``. Missing rows are
gaps in the lines; a missing, truncated or corrupt file is one line naming it, exit 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.codes import PATH_CODES, REASON_NAMES
from maglev_rt.services.recording import (
    Recording,
    RecordingError,
    Series,
    read_recording,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def with_gaps(s: Series) -> tuple[NDArray, NDArray]:
    """``(t_s, values)`` with a NaN row wherever cycles are missing, so that a line
    breaks at a gap instead of joining its two ends."""
    if s.cycle.size < 2:
        return s.t_s, s.values
    jump = np.flatnonzero(np.diff(s.cycle) > 1) + 1
    if jump.size == 0:
        return s.t_s, s.values
    t = np.insert(s.t_s.astype(np.float64), jump, np.nan)
    v = np.insert(s.values.astype(np.float64), jump, np.nan, axis=0)
    return t, v


def missing_cycles(rec: Recording) -> int:
    """Cycles absent from ``/plot/y`` between its first and last row."""
    s = rec.series.get("/plot/y")
    if s is None or s.cycle.size == 0:
        return 0
    return int(s.cycle[-1] - s.cycle[0] + 1 - np.unique(s.cycle).size)


def _ax_series(ax: Axes, rec: Recording, ent: str, label: str | list[str],
               **kw: Any) -> None:
    s = rec.series.get(ent)
    if s is None:
        return
    labels = [label] if isinstance(label, str) else label
    t, v = with_gaps(s)
    for k in range(v.shape[1]):
        ax.plot(t, v[:, k], label=labels[min(k, len(labels) - 1)], **kw)


#: What the codes of ``/qp/path`` and ``/qp/miss`` mean (legend labels), every code from the
#: one table of names (:mod:`maglev_rt.control.codes`): a new code shows.
PATH_LABELS = {k: f"{k} {name}" for k, name in PATH_CODES.items()}
MISS_LABELS = {k: f"{k} {name}" for k, name in enumerate(REASON_NAMES) if k}


def _ax_codes(ax: Axes, rec: Recording, ent: str, labels: dict[int, str], marker: str,
              prefix: str) -> None:
    """One marker series per code present, each named in the legend."""
    s = rec.series.get(ent)
    if s is None:
        return
    v = s.values[:, 0]
    for code, name in labels.items():
        m = v == code
        if np.any(m):
            ax.plot(s.t_s[m], v[m], ls="", marker=marker, ms=3, label=f"{prefix}{name}")


def config_of(rec: Recording) -> dict[str, Any]:
    """The effective configuration stored in ``/config`` (``{}`` if absent or unreadable)."""
    import tomllib

    try:
        return tomllib.loads(rec.config_toml())
    except tomllib.TOMLDecodeError:
        return {}


#: Figure formats (``--format``): PNG for a report, SVG or PDF for a paper.
FORMATS = ("png", "svg", "pdf")


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend, with SVG text kept as text."""
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.fonttype"] = "none"  # SVG text stays text (editable, searchable)
    import matplotlib.pyplot as plt

    return plt


def plot_recording(rec: Recording, out_dir: str | Path, fmt: str = "png") -> list[Path]:
    """Write the figures (``fmt``: png, svg or pdf) and ``events.txt`` into ``out_dir``;
    returns the files written."""
    plt = pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []

    def save(fig: Figure, name: str, *axes: Axes, **legend: Any) -> None:
        """Each of ``axes`` with its legend (``legend``: where) and grid; the figure saved."""
        for ax in axes:
            ax.legend(**(legend or {"loc": "best"}))
            ax.grid(alpha=0.3)
        p = out / f"{name}.{fmt}"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

    gaps = missing_cycles(rec)
    fig, ax = plt.subplots(figsize=(10, 4))
    _ax_series(ax, rec, "/plot/y", "y (gap sensor)", lw=1.0)
    _ax_series(ax, rec, "/plot/r", "r (reference)", lw=1.0, ls="--")
    env = config_of(rec).get("safety", {})
    for key in ("y_min_v", "y_max_v"):
        if key in env:
            ax.axhline(float(env[key]), color="0.3", lw=0.8, ls=":",
                       label=f"envelope {key} {float(env[key]):g} V")
    ax.set(xlabel="t, s", ylabel="V", title="Gap vs reference" + (
        f" ({gaps} cycles missing from the recording: gaps in the lines)" if gaps else ""))
    save(fig, "gap", ax)

    fig, ax = plt.subplots(figsize=(10, 4))
    _ax_series(ax, rec, "/plot/u_cmd", "u commanded", lw=1.0)
    _ax_series(ax, rec, "/plot/u", "u applied", lw=1.0)
    _ax_series(ax, rec, "/plot/u_limits", ["u_min", "u_max"], lw=0.8, color="0.5", ls=":")
    ax.set(xlabel="t, s", ylabel="V", title="Coil voltage")
    save(fig, "coil", ax)

    fig, ax = plt.subplots(figsize=(10, 4))
    _ax_series(ax, rec, "/timing/lateness_us", "wake lateness", lw=0.8)
    _ax_series(ax, rec, "/timing/compute_us", "cycle compute", lw=0.8)
    _ax_series(ax, rec, "/timing/qp_us", "QP solve", lw=0.8)
    cfg = config_of(rec)
    period_us = float(cfg.get("loop", {}).get("period_s", 0.0)) * 1e6
    if period_us > 0:
        dl = cfg.get("deadline", {})
        ax.axhline(period_us, color="k", lw=1.0, ls="-", label=f"period {period_us:g} us")
        for key, name, ls in (("compute_budget_fraction", "compute budget", "--"),
                              ("qp_budget_fraction", "QP budget", ":")):
            if key in dl:
                b = float(dl[key]) * period_us
                ax.axhline(b, color="0.3", lw=1.0, ls=ls,
                           label=f"{name} {b:g} us ({dl[key]:g} x period)")
    ax.set(xlabel="t, s", ylabel="us", title="Timing")
    if any(e in rec.series and np.nanmax(rec.series[e].values, initial=0.0) > 0
           for e in ("/timing/lateness_us", "/timing/compute_us")):
        ax.set_yscale("symlog", linthresh=10.0)
    if period_us > 0:  # the period line is always in view
        ax.set_ylim(top=max(ax.get_ylim()[1], 2.0 * period_us))
    save(fig, "timing", ax)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    _ax_codes(a1, rec, "/qp/path", PATH_LABELS, ".", "path ")
    _ax_codes(a1, rec, "/qp/miss", MISS_LABELS, "x", "deadline ")
    _ax_series(a1, rec, "/qp/iters", "QP iterations", ls="", marker=".", ms=2, color="0.5")
    a1.set(ylabel="code / count", title="Solver (deadline 0 = ok, not drawn)")
    _ax_series(a2, rec, "/qp/slack_v", "output slack", lw=0.8)
    a2.set(xlabel="t, s", ylabel="V")
    save(fig, "solver", a1, a2, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")

    ev = out / "events.txt"
    ev.write_text("".join(f"{t:9.3f} s  cycle {c:7d}  {lv:<5} {txt}\n"
                          for t, c, lv, txt in rec.events))
    files.append(ev)
    return files


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: read the recording (a run's files), write the plots, print their paths."""
    from maglev_rt.services.rrd_files import expand

    p = argparse.ArgumentParser(prog="python -m tools.plot_recording",
                                description="Plots of a maglev_rt Rerun recording. A run "
                                "split into numbered files is read as one (name any of them).")
    p.add_argument("rrd", metavar="RUN.rrd", nargs="+", help="recording file(s)")
    p.add_argument("--out", metavar="DIR", default="plots", help="output folder (default "
                   "./plots)")
    p.add_argument("--format", choices=FORMATS, default="png",
                   help="figure format (default png; svg or pdf for papers)")
    a = p.parse_args(list(argv) if argv is not None else None)
    files = expand(a.rrd)
    try:
        rec = read_recording(files)
    except RecordingError as e:
        print(f"plot_recording: {e}", file=sys.stderr)
        return 2
    if not rec.series:
        print(f"plot_recording: {', '.join(map(str, files))}: no maglev_rt series in it",
              file=sys.stderr)
        return 2
    for f in plot_recording(rec, a.out, a.format):
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
