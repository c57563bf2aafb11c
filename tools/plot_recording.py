"""Plot a maglev_rt recording: ``python -m tools.plot_recording RUN.rrd --out DIR``.

Reads the ``.rrd`` back with :class:`rerun.chunk.RrdReader` (entity paths in
:mod:`maglev_rt.services.telemetry_writer`) and writes PNGs with matplotlib (Agg):
``gap.png`` (gap vs reference), ``coil.png`` (coil voltage commanded vs applied, with the limits),
``timing.png`` (wake lateness, cycle compute, QP time), ``solver.png`` (QP path,
iterations, deadline reasons, slack), plus ``events.txt`` (the text log).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


@dataclass
class Series:
    """One entity's rows, sorted by cycle.

    Attributes
    ----------
    t_s : time since the loop started, s.
    cycle : cycle numbers.
    values : (rows, scalars per row) values.
    """

    t_s: NDArray
    cycle: NDArray
    values: NDArray


@dataclass
class Recording:
    """What :func:`read_recording` found.

    Attributes
    ----------
    series : entity path -> :class:`Series` (every temporal Scalars entity).
    events : ``(t_s, cycle, level, text)`` of ``/events``, in time order.
    static : entity path -> component name -> values of the static chunks.
    blueprints : number of blueprint stores in the file.
    application_id, recording_id : of the (first) recording store.
    """

    series: dict[str, Series] = field(default_factory=dict)
    events: list[tuple[float, int, str, str]] = field(default_factory=list)
    static: dict[str, dict[str, list[object]]] = field(default_factory=dict)
    blueprints: int = 0
    application_id: str = ""
    recording_id: str = ""


def _list_values(col: Any, rows: int) -> NDArray:
    """A ``list<double>`` column as a (rows, k) array (k scalars per row)."""
    import pyarrow as pa

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    k = flat.size // rows if rows else 1
    return flat.reshape(rows, k)


def read_recording(path: str | Path) -> Recording:
    """Read every chunk of the recording store of ``path`` (and count blueprints)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer" for files copied off a live stream
        reader = RrdReader(str(path))
        recs = reader.recordings()
        out = Recording(blueprints=len(reader.blueprints()))
        if not recs:
            return out
        out.application_id, out.recording_id = recs[0].application_id, recs[0].recording_id
        parts: dict[str, list[tuple[NDArray, NDArray, NDArray]]] = {}
        for chunk in reader.stream(store=recs[0]):
            rb = chunk.to_record_batch()
            ent = chunk.entity_path
            names = rb.schema.names
            if chunk.is_static:
                d = out.static.setdefault(ent, {})
                for n in names:
                    if not n.startswith("rerun."):
                        d[n] = rb.column(n).to_pylist()
                continue
            if "t" not in names or "cycle" not in names:
                continue
            t_s = rb.column("t").cast("int64").to_numpy() * 1e-9
            cyc = rb.column("cycle").to_numpy()
            if "Scalars:scalars" in names:
                v = _list_values(rb.column("Scalars:scalars"), rb.num_rows)
                parts.setdefault(ent, []).append((t_s, cyc, v))
            if "TextLog:text" in names:
                texts = rb.column("TextLog:text").to_pylist()
                levels = (rb.column("TextLog:level").to_pylist() if "TextLog:level" in names
                          else [[""]] * rb.num_rows)
                for t, c, txt, lv in zip(t_s, cyc, texts, levels, strict=True):
                    out.events.append((float(t), int(c), (lv or [""])[0], (txt or [""])[0]))
    for ent, ps in parts.items():
        t = np.concatenate([p[0] for p in ps])
        c = np.concatenate([p[1] for p in ps])
        v = np.concatenate([p[2] for p in ps])
        o = np.argsort(c, kind="stable")
        out.series[ent] = Series(t[o], c[o], v[o])
    out.events.sort(key=lambda e: (e[1], e[0]))
    return out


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
    if not Path(a.rrd).is_file():
        print(f"plot_recording: {a.rrd}: no such file", file=sys.stderr)
        return 2
    rec = read_recording(a.rrd)
    if not rec.series:
        print(f"plot_recording: {a.rrd}: no maglev_rt series in it", file=sys.stderr)
        return 1
    for f in plot_recording(rec, a.out):
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
