"""Recording files: how a run's numbered files are named, found, checked and pruned.

A run writes one Rerun recording (one recording id). With ``telemetry.max_file_mb`` or
``telemetry.rotate_s`` it is split into numbered files, each a complete ``.rrd`` (its own
header, footer, blueprint and static data: ``/config``, ``/model``, series styles), so
any one of them opens on its own in a viewer::

    runs/20261215-101500.rrd            part 1 (the path printed at start, --record PATH)
    runs/20261215-101500.part-002.rrd   part 2
    runs/20261215-101500.part-003.rrd   part 3, ...

Part k+1 starts with the row after the last row of part k (README, "Long runs"); readers
take a run's files in part order (:func:`run_files`) and concatenate them. :func:`prune`
applies ``telemetry.keep_files``.
"""

from __future__ import annotations

import contextlib
import glob
import re
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

_PART = re.compile(r"^(?P<base>.+)\.part-(?P<k>\d{3,})\.rrd$")


class RecordingError(Exception):
    """The file is not a readable maglev_rt recording (the message names it: missing,
    truncated, corrupt, not a recording). :mod:`maglev_rt.services.recording` re-exports
    it."""


def part_path(first: str | Path, k: int) -> Path:
    """The path of part ``k`` (1-based) of the run whose first file is ``first``."""
    p = Path(first)
    if k <= 1:
        return p
    return p.with_name(f"{p.name.removesuffix('.rrd')}.part-{k:03d}.rrd")


def run_files(path: str | Path) -> list[Path]:
    """Every file of the run ``path`` belongs to, in part order (the first one may have been
    pruned by ``keep_files``: then the run starts at its oldest remaining part)."""
    p = Path(path)
    m = _PART.match(p.name)
    first = p.with_name(m["base"] + ".rrd") if m else p
    base = first.name.removesuffix(".rrd")
    parts = []
    for q in first.parent.glob(f"{glob.escape(base)}.part-*.rrd"):
        m = _PART.match(q.name)
        if m and m["base"] == base:
            parts.append((int(m["k"]), q))
    files = [first] if first.exists() else []
    return files + [q for _, q in sorted(parts)]


def expand(paths: Iterable[str | Path]) -> list[Path]:
    """The files to read for the paths given on a command line: each path's whole run (a
    path that is not a file is kept, for the caller to report)."""
    out: list[Path] = []
    for p in paths:
        files = run_files(p) if Path(p).is_file() else [Path(p)]
        out += [f for f in files if f not in out]
    return out


def not_a_file(path: str | Path) -> str:
    """Why ``path`` is not a recording file: "is a directory, not a recording file", "not a
    regular file" or "no such file"."""
    p = Path(path)
    if p.is_dir():
        return "is a directory, not a recording file"
    return "not a regular file" if p.exists() else "no such file"


@contextlib.contextmanager
def rrd_reader(path: str | Path) -> Iterator[Any]:
    """A :class:`rerun.chunk.RrdReader` of ``path``; what goes wrong while reading it is a
    :class:`RecordingError` naming the file (no such file, not an RRD file, truncated,
    corrupt)."""
    if not Path(path).is_file():
        raise RecordingError(f"{path}: {not_a_file(path)}")
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer" for files copied off a live stream
            yield RrdReader(str(path))
    except RecordingError:
        raise
    except Exception as e:  # the reader's RuntimeError says what: truncated, CRC, header
        raise RecordingError(f"{path}: {describe_read_error(e)}") from e


def check_rrd(path: str | Path) -> None:
    """Read every chunk of ``path``; raise :class:`RecordingError` naming the file and what
    is wrong (no such file, not an RRD file, truncated, CRC error, no recording in it)."""
    with rrd_reader(path) as reader:
        recs = reader.recordings()
        if not recs:
            raise RecordingError(f"{path}: no recording in it (not written by maglev-rt?)")
        for store in recs:
            for _ in reader.stream(store=store):
                pass


def describe_read_error(e: Exception) -> str:
    """What the reader's exception says is wrong with a file, in a few words."""
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    msg = re.sub(r"^Failed to read RRD file at .*?: ", "", msg)
    span = re.search(r"\(start (\d+), length \d+\) exceeds file size \((\d+)\)", msg)
    beyond = span is not None and int(span[1]) >= int(span[2])  # no cut makes such an offset
    if "RrdFooter" not in msg and not beyond and (
            "exceeds file size" in msg or "too small" in msg or "unexpected end" in msg.lower()):
        return f"truncated or incomplete recording ({msg})"
    if "FourCC" in msg or "Not an RRD" in msg:
        return f"not a Rerun recording ({msg})"
    return f"corrupt recording ({msg})"  # a CRC error, among others


def prune(directory: str | Path, keep: int, protect: Iterable[str | Path] = ()) -> list[Path]:
    """Delete the oldest ``.rrd`` files of ``directory`` beyond ``keep`` (0: none), never
    those in ``protect``; returns the deleted paths."""
    if keep <= 0:
        return []
    keep_set = {Path(p).resolve() for p in protect}
    files = sorted(Path(directory).glob("*.rrd"), key=lambda q: (q.stat().st_mtime, q.name))
    gone: list[Path] = []
    for q in files:
        if len(files) - len(gone) <= keep:
            break
        if q.resolve() not in keep_set:
            with contextlib.suppress(OSError):
                q.unlink()
                gone.append(q)
    return gone
