"""``maglev-rt calibrate``: the DAQ card's two-point calibration of y and u
(``docs/daq-wiring.md``, "Calibration") written into a configuration file.

Each signal is a straight line through two measured points, ``CARD_V:TRUE_V``:

* y: the card's input reading (V, as read with ``ai_gain = 1``, ``ai_offset_v = 0``) and
  the sensor voltage y measured at the sensor's output at the same moment:
  ``y = ai_gain * card + ai_offset_v``;
* u: the card's output voltage and the coil driver's input u measured with it:
  ``card = ao_gain * u + ao_offset_v``.

The points come from ``--y-points`` / ``--u-points`` (scripts), or are asked for on a
terminal. The keys are written into ``[hal.daq]`` of the file in place (its previous content
kept as ``FILE.bak``), or into a copy with ``--out``; the result is read back with the
config loader before anything is replaced. Bad input: every problem at once, exit 2.
"""

from __future__ import annotations

import math
import re
import shutil
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from maglev_rt.config import ConfigError, load_config, parse_config

#: A usable gain needs points this far apart on both axes, V.
MIN_SPAN_V = 0.1
_KEYS = {"y": ("ai_gain", "ai_offset_v"), "u": ("ao_gain", "ao_offset_v")}
_GUIDE = {
    "y": ("Sensor y: put the sphere (or a spacer) at two heights far apart; at each, read the"
          " card's input (docs/daq-wiring.md, step 3, with ai_gain = 1, ai_offset_v = 0) and"
          " measure the sensor's output with a multimeter."),
    "u": ("Coil u (sphere removed): set the card's output to two voltages far apart"
          " (docs/daq-wiring.md, step 4, with ao_gain = 1, ao_offset_v = 0); at each, measure"
          " the coil driver's input u with a multimeter."),
}
_TRUE = {"y": "sensor y", "u": "driver input u"}


def add_calibrate_parser(sub: Any) -> None:
    """Register ``maglev-rt calibrate``."""
    p = sub.add_parser(
        "calibrate", help="two-point calibration of the DAQ card's y and u into a config",
        description="Compute [hal.daq] ai_gain/ai_offset_v (y) and ao_gain/ao_offset_v (u) "
        "from two measured points each and write them into CONFIG (in place, the previous "
        "content kept as CONFIG.bak; or into --out). Points not given as flags are asked for "
        "on a terminal. Exit 2 on bad input (every problem listed).",
        epilog="example: maglev-rt calibrate rig.toml --y-points 0.52:0.50,3.96:4.00 "
        "--u-points 2.0:-3.0,10.0:5.0")
    p.add_argument("config", metavar="CONFIG", help="the configuration file to calibrate "
                   "(created when missing)")
    p.add_argument("--y-points", metavar="CARD_V:Y_V,CARD_V:Y_V",
                   help="card input reading and measured sensor voltage, at two points")
    p.add_argument("--u-points", metavar="CARD_V:U_V,CARD_V:U_V",
                   help="card output voltage and measured driver input, at two points")
    p.add_argument("--out", metavar="PATH", help="write a copy here, leave CONFIG as it is")
    p.set_defaults(main=cmd_calibrate)


def parse_points(text: str, what: str, problems: list[str]) -> list[tuple[float, float]]:
    """``"C1:T1,C2:T2"`` as two (card, true) pairs; a problem appended for bad input."""
    pts: list[tuple[float, float]] = []
    for item in text.split(","):
        a, sep, b = item.strip().partition(":")
        try:
            pt = (float(a), float(b))
        except ValueError:
            pt = (math.nan, math.nan)
        if not sep or not all(math.isfinite(v) for v in pt):
            problems.append(f"--{what}-points: {item.strip()!r} is not CARD_V:TRUE_V"
                            " (two finite numbers in volts)")
            return []
        pts.append(pt)
    if len(pts) != 2:
        problems.append(f"--{what}-points: {len(pts)} point(s), two are needed")
        return []
    return pts


def fit(points: list[tuple[float, float]], what: str,
        problems: list[str]) -> tuple[float, float] | None:
    """(gain, offset V) of the line through the two points; for y ``true = gain * card +
    offset``, for u ``card = gain * true + offset``."""
    (c1, t1), (c2, t2) = points
    if abs(c2 - c1) < MIN_SPAN_V or abs(t2 - t1) < MIN_SPAN_V:
        problems.append(f"--{what}-points: the two points must differ by >= {MIN_SPAN_V} V "
                        f"in both the card's and the {_TRUE[what]}'s voltage (got {c1:g}:{t1:g}"
                        f" and {c2:g}:{t2:g}): move them apart")
        return None
    if what == "y":
        gain = (t2 - t1) / (c2 - c1)
        return round(gain, 6), round(t1 - gain * c1, 6)
    gain = (c2 - c1) / (t2 - t1)
    return round(gain, 6), round(c1 - gain * t1, 6)


def set_daq_keys(text: str, values: dict[str, float]) -> str:
    """``text`` (TOML) with ``values`` set in its ``[hal.daq]`` table (lines replaced or
    added after the table's last key; the table appended when there is none)."""
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    head = next((i for i, ln in enumerate(lines)
                 if re.match(r"\s*\[\s*hal\s*\.\s*daq\s*\]\s*(#.*)?$", ln)), None)
    if head is None:
        return "".join(lines) + "\n[hal.daq]\n" + "".join(
            f"{k} = {v!r}\n" for k, v in values.items())
    end = next((i for i in range(head + 1, len(lines)) if re.match(r"\s*\[", lines[i])),
               len(lines))
    last = head
    todo = dict(values)
    for i in range(head + 1, end):
        m = re.match(r"\s*([A-Za-z0-9_]+)\s*=", lines[i])
        if m:
            last = i
            if m[1] in todo:
                lines[i] = f"{m[1]} = {todo.pop(m[1])!r}\n"
    lines[last + 1:last + 1] = [f"{k} = {v!r}\n" for k, v in todo.items()]
    return "".join(lines)


def _ask(what: str, ask: Callable[[str], str]) -> str:
    """The two points of ``what`` typed at a terminal, as ``C1:T1,C2:T2`` ("" skips)."""
    print(_GUIDE[what])
    got = []
    for n in (1, 2):
        card = ask(f"  point {n}: card voltage, V (Enter: leave {what} as it is): ").strip()
        if not card:
            return ""
        got.append(f"{card}:{ask(f'  point {n}: measured {_TRUE[what]}, V: ').strip()}")
    return ",".join(got)


def cmd_calibrate(args: Any, ask: Callable[[str], str] = input) -> int:
    """``maglev-rt calibrate``: 0 written, 2 bad input (every problem printed)."""
    problems: list[str] = []
    given = {"y": args.y_points, "u": args.u_points}
    if sys.stdin.isatty():  # ask for what the flags do not give (Enter skips a signal)
        try:
            for what in ("y", "u"):
                if given[what] is None:
                    given[what] = _ask(what, ask) or None
        except EOFError:
            pass
    if given["y"] is None and given["u"] is None:
        problems.append("give --y-points and/or --u-points" + (
            "" if sys.stdin.isatty() else " (standard input is not a terminal, so there is"
            " nothing to ask)"))
    src = Path(args.config)
    target = Path(args.out) if args.out else src
    text = ""
    try:
        text = src.read_text() if src.exists() else ""
        load_config(src if src.exists() else None)
    except (OSError, ConfigError) as e:
        problems.append(f"{src}: cannot calibrate this file as it is: {e}")
    values: dict[str, float] = {}
    for what, spec in given.items():
        pts = parse_points(spec, what, problems) if spec is not None else []
        line = fit(pts, what, problems) if pts else None
        if line is not None:
            values.update(zip(_KEYS[what], line, strict=True))
    new_text = set_daq_keys(text, values) if values else text
    cfg = None
    if values:
        try:
            cfg = parse_config(tomllib.loads(new_text), str(target))
        except (ConfigError, tomllib.TOMLDecodeError) as e:
            problems.append(f"the calibrated keys do not make a valid configuration:\n{e}")
        if cfg is not None:
            daq = cfg.hal.daq
            wrong = [k for k, v in values.items() if getattr(daq, k) != v]
            if wrong:
                problems.append(f"{src} sets {', '.join(wrong)} in a way calibrate cannot edit"
                                " (a dotted key or an inline table): set them by hand: "
                                + ", ".join(f"{k} = {values[k]!r}" for k in wrong))
    if problems:
        for p in problems:
            print(f"maglev-rt calibrate: {p}", file=sys.stderr)
        return 2
    assert cfg is not None
    d = cfg.hal.daq
    if "ai_gain" in values:
        print(f"maglev-rt calibrate: y = {d.ai_gain:g} * card + {d.ai_offset_v:g} V "
              f"(ai_gain = {d.ai_gain!r}, ai_offset_v = {d.ai_offset_v!r})")
    if "ao_gain" in values:
        print(f"maglev-rt calibrate: card = {d.ao_gain:g} * u + {d.ao_offset_v:g} V "
              f"(ao_gain = {d.ao_gain!r}, ao_offset_v = {d.ao_offset_v!r})")
    backup = src.with_name(src.name + ".bak")
    kept = ""
    if target == src and src.exists():
        shutil.copy2(src, backup)
        kept = f" (previous content in {backup})"
    tmp = target.with_name(f".{target.name}.partial")
    tmp.write_text(new_text)
    tmp.replace(target)
    print(f"maglev-rt calibrate: wrote [hal.daq] of {target}{kept}")
    return 0
