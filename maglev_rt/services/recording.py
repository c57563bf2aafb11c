"""Reading a maglev_rt recording (``.rrd``) back: series, events, the recorded config, and
one row per cycle.

The one reader of recordings: ``maglev-rt export``, ``identify`` and ``tools/plot_recording``
all go through :func:`read_recording` (with :class:`rerun.chunk.RrdReader`; entity paths in
:mod:`maglev_rt.services.telemetry_writer`). A file that is not a readable recording
(truncated, corrupt, empty) raises :class:`RecordingError` with one line naming it.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.config import Config
from maglev_rt.services.rrd_files import RecordingError, expand, rrd_reader
from maglev_rt.services.telemetry_writer import SERIES_COLUMNS


@dataclass
class Series:
    """One entity's rows, sorted by cycle.

    Attributes
    ----------
    t_s : (rows,) time since the loop started, s.
    cycle : (rows,) cycle numbers.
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
    path : the file read.
    """

    series: dict[str, Series] = field(default_factory=dict)
    events: list[tuple[float, int, str, str]] = field(default_factory=list)
    static: dict[str, dict[str, list[object]]] = field(default_factory=dict)
    blueprints: int = 0
    application_id: str = ""
    recording_id: str = ""
    path: str = ""

    def config_toml(self) -> str:
        """The effective configuration the run used (``/config``), as TOML ("" if absent)."""
        doc = self.static.get("/config", {})
        for k, v in doc.items():
            if k.endswith(":text") and v:
                text = v[0][0] if isinstance(v[0], list) else v[0]
                m = re.search(r"```toml\n(.*)```", str(text), re.S)
                return m.group(1) if m else str(text)
        return ""


def recorded_config(rec: Recording) -> Config:
    """The configuration the run was recorded with (``/config``).

    Raises
    ------
    RecordingError : the recording has no ``/config``, or it does not load.
    """
    import tomllib

    from maglev_rt.config import ConfigError, parse_config

    text = rec.config_toml()
    if not text:
        raise RecordingError(f"{rec.path}: no /config in the recording; pass --config PATH")
    try:
        return parse_config(tomllib.loads(text), f"{rec.path} /config")
    except (ConfigError, tomllib.TOMLDecodeError) as e:
        raise RecordingError(f"{rec.path}: its /config does not load "
                             f"({str(e).splitlines()[0]}); pass --config PATH") from e


def _list_values(col: Any, rows: int) -> NDArray:
    """A ``list<double>`` column as a (rows, k) array (k scalars per row)."""
    import pyarrow as pa

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    k = flat.size // rows if rows else 1
    return flat.reshape(rows, k)


def read_recording(path: str | Path | Sequence[str | Path]) -> Recording:
    """Read a recording: one file, or a run's numbered files (a list, in part order; see
    :mod:`maglev_rt.services.rrd_files`, whose :func:`~maglev_rt.services.rrd_files.expand`
    turns a command line's paths into that list), concatenated into one.

    Raises
    ------
    RecordingError : no such file, or not a readable Rerun recording (the message names the
        file and says whether it is truncated, corrupt or not a recording at all).
    """
    paths = [path] if isinstance(path, str | Path) else list(path)
    out = Recording(path=str(paths[0]) if paths else "")
    parts: dict[str, list[tuple[NDArray, NDArray, NDArray]]] = {}
    for i, p in enumerate(paths):
        with rrd_reader(p) as reader:
            _read(reader, out, parts, first=i == 0)
    for ent, ps in parts.items():
        t, c, v = (np.concatenate([q[j] for q in ps]) for j in range(3))
        o = np.argsort(c, kind="stable")
        out.series[ent] = Series(t[o], c[o], v[o])
    out.events.sort(key=lambda e: (e[1], e[0]))
    return out


def _read(reader: Any, out: Recording, parts: dict[str, list[tuple[NDArray, NDArray, NDArray]]],
          first: bool) -> None:
    """Add one file's content (a part of the run) to ``out``; its series' chunks to
    ``parts``."""
    recs = reader.recordings()
    out.blueprints += len(reader.blueprints())
    if not recs:
        return
    if first:
        out.application_id, out.recording_id = recs[0].application_id, recs[0].recording_id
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
    for ent, ps in parts.items():  # joined per file: chunks that do not fit name their file
        ts, cs, vs = (np.concatenate([q[j] for q in ps]) for j in range(3))
        parts[ent] = [(ts, cs, vs)]


# ------------------------------------------------------------------ one row per cycle

#: Stats columns without a unit in their name -> the export's column name (with its unit).
_UNITLESS = {"qp_path": "qp_path_code", "qp_status": "qp_status_code",
             "qp_iters": "qp_iters_count", "state": "state_code", "miss": "miss_code",
             "skipped": "skipped_periods"}
#: Entities that are not stats columns -> their export columns.
_EXTRA = {"/plot/u_limits": ("u_min_v", "u_max_v"), "/qp/misses": ("qp_misses_count",),
          "/telemetry/dropped_rows": ("dropped_rows_count",)}
#: Entities for the eye only, left out of the table: ``/state/<name>`` repeats
#: ``state_code``; the envelope and the period and budget lines are the config's constants
#: (two points per batch).
_VIEW_ONLY = ("/state/", "/plot/envelope", "/timing/budgets_us")


def column_names(entity: str, k: int) -> tuple[str, ...]:
    """Export column names (units in the names) of an entity with ``k`` scalars per row."""
    if entity in SERIES_COLUMNS:
        names = tuple(_UNITLESS.get(c, c) for c in SERIES_COLUMNS[entity])
    elif entity in _EXTRA:
        names = _EXTRA[entity]
    else:  # not written by this version: keep it, named after its path
        base = entity.strip("/").replace("/", "_")
        names = (base,) if k == 1 else tuple(f"{base}_{i}" for i in range(k))
    if len(names) != k:
        names = tuple(f"{names[0]}_{i}" for i in range(k))
    return names


def cycle_table(rec: Recording) -> dict[str, NDArray]:
    """Every series of the recording, one row per recorded cycle.

    Returns
    -------
    column name -> (rows,) array: ``cycle``, ``t_s`` first, then every scalar of every
    entity (NaN where an entity has no row at that cycle, e.g. ``dropped_rows_count``), and
    ``event_text`` last (the ``/events`` text log at its cycle: level and text, several
    joined by ``" | "``; empty where none).
    """
    if not rec.series:
        return {"cycle": np.zeros(0, np.int64), "t_s": np.zeros(0)}
    cycles = np.unique(np.concatenate([s.cycle for s in rec.series.values()]))
    t_s = np.full(cycles.size, np.nan)
    out: dict[str, NDArray] = {"cycle": cycles.astype(np.int64), "t_s": t_s}
    for ent in sorted(rec.series, key=_entity_order):
        if ent.startswith(_VIEW_ONLY):
            continue
        s = rec.series[ent]
        idx = np.searchsorted(cycles, s.cycle)
        t_s[idx] = s.t_s
        for j, name in enumerate(column_names(ent, s.values.shape[1])):
            col = np.full(cycles.size, np.nan)
            col[idx] = s.values[:, j]
            out[name] = col
    events = np.full(cycles.size, "", dtype=object)
    for _, c, level, text in rec.events:  # /events: at its cycle, several joined by " | "
        i = int(np.searchsorted(cycles, c))
        if i < cycles.size and cycles[i] == c:
            line = f"{level} {text}".strip()
            events[i] = f"{events[i]} | {line}" if events[i] else line
    out["event_text"] = events
    return out


def _entity_order(ent: str) -> tuple[int, str]:
    known = list(SERIES_COLUMNS) + list(_EXTRA)
    return (known.index(ent), ent) if ent in known else (len(known), ent)


def write_csv(table: dict[str, NDArray], path: str | Path) -> int:
    """Write the table as CSV (header row, empty cells for NaN); returns the rows written."""
    names = list(table)
    cols = [table[n] for n in names]
    kinds = ["i" if np.issubdtype(c.dtype, np.integer) else "s" if c.dtype == object else "f"
             for c in cols]
    n = len(cols[0]) if cols else 0
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(n):
            w.writerow([int(c[i]) if k == "i" else c[i] if k == "s" else _cell(float(c[i]))
                        for c, k in zip(cols, kinds, strict=True)])
    return n


def _cell(v: float) -> str:
    if math.isnan(v):
        return ""
    return repr(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)


def write_parquet(table: dict[str, NDArray], path: str | Path) -> int:
    """Write the table as Parquet (needs pyarrow); returns the rows written."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise RecordingError("--parquet needs pyarrow: pip install 'maglev-rt[parquet]'") from e
    pq.write_table(pa.table({k: pa.array(v.tolist() if v.dtype == object else v)
                             for k, v in table.items()}), str(path))
    return len(next(iter(table.values()))) if table else 0


# ------------------------------------------------------------------ maglev-rt export


def add_export_parser(sub: Any) -> None:
    """Register ``maglev-rt export``."""
    e = sub.add_parser("export", help="a recording as a table: one row per cycle (CSV or "
                       "Parquet)", description="Write every series of a recording (.rrd) "
                       "as one row per cycle, units in the column names (y_v in V, "
                       "lateness_us in us, ...). Exit 2 on an unreadable recording.")
    e.add_argument("rrd", metavar="RUN.rrd", help="the recording")
    out = e.add_mutually_exclusive_group(required=True)
    out.add_argument("--csv", metavar="OUT.csv", help="write CSV (empty cell: no value)")
    out.add_argument("--parquet", metavar="OUT.parquet", help="write Parquet (needs pyarrow)")
    e.set_defaults(main=cmd_export)


def cmd_export(args: Any) -> int:
    """``maglev-rt export``: 0 written, 2 unreadable recording or output."""
    import os
    import sys

    target = Path(args.csv or args.parquet)
    tmp = target.with_name(f".{target.name}.partial")
    try:
        rec = read_recording(expand([args.rrd]))  # a numbered run: all its files
        if not rec.series:
            raise RecordingError(f"{args.rrd}: no maglev_rt series in it")
        table = cycle_table(rec)
        rows = (write_csv if args.csv else write_parquet)(table, tmp)
        os.replace(tmp, target)
    except (RecordingError, OSError) as e:
        tmp.unlink(missing_ok=True)
        print(f"maglev-rt export: {e}", file=sys.stderr)
        return 2
    print(f"maglev-rt export: {rows} cycles x {len(table)} columns -> {target}")
    return 0
