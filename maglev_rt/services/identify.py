"""``maglev-rt identify RUN.rrd``: the rig's parameters from a closed-loop recording.

Reads the recording (:mod:`maglev_rt.services.recording`), takes the longest stretch of
consecutive ``running`` cycles with a valid reading, fits eq. (3) with
:func:`maglev_rt.control.identify.identify` starting from the ``[rig]`` the run was recorded
with (``/config`` in the recording, or ``--config``), and reports the parameters with their
95 % intervals, the fit and validation rms, the derived prediction model ``Ad``, ``Bd`` at
the operating point, a ``[rig]`` snippet and a plot of measured against predicted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from maglev_rt.config import ConfigError, load_config
from maglev_rt.control.identify import PARAM_FIELDS, PARAM_UNITS, Fit, Record, identify
from maglev_rt.control.plant import PlantParams, prediction_model
from maglev_rt.runtime.supervisor import RUNNING
from maglev_rt.services.recording import (
    RecordingError,
    cycle_table,
    read_recording,
    recorded_config,
)
from maglev_rt.services.rrd_files import expand

#: Travel from which the sensor's y0 and gamma are tried by default, V (they are kept only
#: when the fit determines them, see :data:`POOR_CI`; why 2.5 V: ``docs/measurements.md``).
DEFAULT_TRAVEL_V = 2.5
#: A fitted parameter whose 95 % half-interval exceeds this share of its value is flagged.
POOR_CI = 0.1


class IdentifyError(Exception):
    """A usage problem (one line, exit 2)."""


def add_identify_parser(sub: Any) -> None:
    """Register ``maglev-rt identify``."""
    p = sub.add_parser(
        "identify", help="fit the rig's K, i0 (and sensor y0, gamma) from a recording",
        description="Fit the physical parameters of eq. (3) that vary between rigs (K and "
        "the current offset i0; the sensor's offset y0 and gain gamma too when the record "
        "spans --travel-v of travel) to a closed-loop recording, e.g. of a PRBS or chirp "
        "run ([reference] kind = \"prbs\"). Prints the values with 95 % intervals, the fit "
        "and held-out validation rms (V) and the derived model's Ad, Bd. Exit 2 on an "
        "unreadable recording or a record too short to fit.")
    p.add_argument("rrd", metavar="RUN.rrd", help="the recording")
    p.add_argument("--json", metavar="OUT", help="write {params, ci95, fit_rms_v, "
                   "validation_rms_v} as JSON")
    p.add_argument("--config-snippet", metavar="OUT.toml", help="write the identified [rig] "
                   "keys (and the derived Ad, Bd as comments)")
    p.add_argument("--plot", metavar="OUT.png", help="plot measured vs predicted on the "
                   "held-out part (needs matplotlib)")
    p.add_argument("--config", metavar="PATH", help="the run's configuration, if the "
                   "recording has none (default: the one recorded in /config)")
    p.add_argument("--fit", metavar="NAMES", help="parameters to fit, comma-separated from "
                   f"{','.join(PARAM_FIELDS)} (default: K,i0, plus y0,gamma with enough travel)")
    p.add_argument("--travel-v", type=float, default=DEFAULT_TRAVEL_V, metavar="V",
                   help="travel (1st to 99th percentile of y) from which y0 and gamma are "
                   f"fitted too (default {DEFAULT_TRAVEL_V:g}: near one operating point they "
                   "are nearly collinear with K)")
    p.add_argument("--y-bar", type=float, metavar="V", help="operating point of the derived "
                   "model (default: the excitation's operating point, else controller.y_bar_v)")
    p.add_argument("--window-s", type=float, default=0.1, metavar="S",
                   help="length of one shooting window (default 0.1 s)")
    p.add_argument("--validation-fraction", type=float, default=0.3, metavar="F",
                   help="share of the record held out for validation (default 0.3)")
    p.set_defaults(main=cmd_identify)


def running_record(table: dict[str, np.ndarray]) -> Record:
    """The longest stretch of consecutive running cycles with a finite reading and input."""
    ok = ((table.get("state_code", np.zeros(0)) == RUNNING) & np.isfinite(table["y_v"])
          & np.isfinite(table["u_v"]))
    cyc = table["cycle"]
    # a break wherever a row is not ok or a cycle is missing (telemetry drops)
    brk = np.ones(cyc.size, dtype=bool)
    brk[1:] = np.diff(cyc) != 1
    run_id = np.cumsum(brk | ~ok)
    best = np.zeros(cyc.size, dtype=bool)
    if ok.any():
        ids, counts = np.unique(run_id[ok], return_counts=True)
        best = ok & (run_id == ids[np.argmax(counts)])
    idx = np.flatnonzero(best)
    return Record(table["t_s"][idx], table["y_v"][idx], table["u_v"][idx])


def fit_names_for(span_v: float, arg: str | None, travel_v: float) -> tuple[str, ...]:
    """The parameters to fit: ``--fit``, else K, i0 (+ y0, gamma with ``span_v`` of travel)."""
    if arg:
        names = tuple(n.strip() for n in arg.split(",") if n.strip())
        bad = [n for n in names if n not in PARAM_FIELDS]
        if bad or not names:
            raise IdentifyError(f"--fit {arg}: expected names from {', '.join(PARAM_FIELDS)}")
        return names
    return ("K", "i0", "y0", "gamma") if span_v >= travel_v else ("K", "i0")


def poorly_determined(fit: Fit) -> list[str]:
    """The fitted parameters whose 95 % half-interval exceeds :data:`POOR_CI` of the value."""
    return [k for k, v in fit.params.items()
            if v and (fit.ci95[k][1] - fit.ci95[k][0]) / 2 > POOR_CI * abs(v)]


def rig_snippet(fit: Fit, source: str, y_bar_v: float, period_s: float) -> str:
    """The ``[rig]`` TOML of the fitted parameters (its keys are the :class:`PlantParams`
    fields), with the derived model as comments."""
    m = prediction_model(fit.plant, y_bar_v, period_s, "derived")
    lines = [f"# Identified by `maglev-rt identify {source}`: fit rms {fit.fit_rms_v * 1e3:.2f}"
             f" mV, validation rms {fit.validation_rms_v * 1e3:.2f} mV.",
             f"# Derived prediction model at y_bar = {y_bar_v:g} V, T = {period_s * 1e3:g} ms"
             " (controller.model = \"derived\" or \"scheduled\" uses it):",
             f"#   Ad = {np.array2string(m.ad, precision=6, separator=', ')}".replace("\n", ""),
             f"#   Bd = {np.array2string(m.bd, precision=6, separator=', ')}".replace("\n", ""),
             f"#   u_bar = {m.u_bar_v:.6g} V", "[rig]"]
    for k, v in fit.params.items():
        lo, hi = fit.ci95[k]
        lines.append(f"{PARAM_FIELDS[k]} = {v!r}  # 95 % CI [{lo:.6g}, {hi:.6g}] {PARAM_UNITS[k]}")
    return "\n".join(lines) + "\n"


def _write(path: str, text: str) -> None:
    tmp = Path(path).with_name(f".{Path(path).name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def _plot(fit: Fit, path: str, source: str) -> None:
    try:
        import matplotlib
    except ImportError as e:
        raise IdentifyError("--plot needs matplotlib: pip install 'maglev-rt[tools]'") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, meas, pred = fit.validation
    f, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True,
                               gridspec_kw={"height_ratios": [3, 1]})
    a1.plot(t, meas, ".", ms=2, label="measured y")
    a1.plot(t, pred, "-", lw=1.0, label="predicted (identified model, per window)")
    a1.set(ylabel="y, V", title=f"{source}: held-out part, validation rms "
           f"{fit.validation_rms_v * 1e3:.2f} mV")
    a1.legend(loc="best")
    a1.grid(alpha=0.3)
    a2.plot(t, meas - pred, lw=0.6)
    a2.set(xlabel="t, s", ylabel="residual, V")
    a2.grid(alpha=0.3)
    f.tight_layout()
    tmp = Path(path).with_name(f".{Path(path).name}.partial.png")
    f.savefig(tmp, dpi=110)
    plt.close(f)
    os.replace(tmp, path)


def cmd_identify(args: argparse.Namespace) -> int:
    """``maglev-rt identify``: 0 identified, 2 bad input."""
    try:
        return _identify(args)
    except (IdentifyError, RecordingError, OSError, ImportError) as e:
        print(f"maglev-rt identify: {e}", file=sys.stderr)
        return 2


def _identify(args: argparse.Namespace) -> int:
    rec = read_recording(expand([args.rrd]))  # a numbered run: all its files
    try:
        cfg = load_config(args.config) if args.config else recorded_config(rec)
    except ConfigError as e:
        raise IdentifyError(str(e).splitlines()[0]) from e
    table = cycle_table(rec)
    if "u_v" not in table or "y_v" not in table:
        raise IdentifyError(f"{args.rrd}: no /plot/y and /plot/u series in it")
    data = running_record(table)
    if data.t_s.size == 0:
        raise IdentifyError(f"{args.rrd}: no running cycles with a valid reading (the run "
                            "never levitated the sphere?)")
    period_s = cfg.loop.period_s
    window = max(3, round(args.window_s / period_s))
    span = float(np.percentile(data.y_v, 99) - np.percentile(data.y_v, 1))
    names = fit_names_for(span, args.fit, args.travel_v)
    nominal: PlantParams = cfg.rig.plant_params()
    print(f"maglev-rt identify: {args.rrd}: {data.t_s.size} running cycles "
          f"({data.t_s.size * period_s:.1f} s), travel {span:.2f} V; fitting "
          f"{', '.join(names)} (windows of {window} samples, "
          f"{args.validation_fraction:.0%} held out)", flush=True)
    try:
        fit = identify(data, nominal, cfg.rig.slew_v_per_s, names, window,
                       args.validation_fraction)
        if args.fit is None and len(names) > 2 and poorly_determined(fit):
            print(f"(sensor y0, gamma not determined by this record (95 % half-interval > "
                  f"{POOR_CI:.0%}: {', '.join(poorly_determined(fit))}); fitting K, i0 alone "
                  "with y0, gamma as recorded)")
            names = ("K", "i0")
            fit = identify(data, nominal, cfg.rig.slew_v_per_s, names, window,
                           args.validation_fraction)
    except ValueError as e:
        raise IdentifyError(f"{args.rrd}: {e}") from e
    ref = cfg.reference
    y_bar = (args.y_bar if args.y_bar is not None else
             ref.operating_point_v if ref.kind != "steps" else cfg.controller.y_bar_v)
    model = prediction_model(fit.plant, y_bar, period_s, "derived")
    nominal_model = prediction_model(nominal, y_bar, period_s, "derived")
    print(f"{'parameter':<10} {'recorded':>12} {'identified':>12} {'95 % CI':>27} "
          f"{'change':>8}")
    for k, v in fit.params.items():
        v0 = float(getattr(nominal, PARAM_FIELDS[k]))
        lo, hi = fit.ci95[k]
        ch = f"{100 * (v / v0 - 1):+.2f} %" if v0 else "-"
        print(f"{k + ' ' + PARAM_UNITS[k]:<10} {v0:>12.6g} {v:>12.6g} "
              f"{'[' + f'{lo:.6g}, {hi:.6g}' + ']':>27} {ch:>8}")
    poor = poorly_determined(fit)
    if poor:
        print(f"maglev-rt identify: warning: {', '.join(poor)} poorly determined (95 % "
              f"half-interval > {POOR_CI:.0%} of the value): excite more, longer, or fit fewer "
              "parameters (--fit K,i0)", file=sys.stderr)
    if "y0" not in names and args.fit is None:
        print(f"(sensor y0, gamma kept as recorded: travel {span:.2f} V < --travel-v "
              f"{args.travel_v:g} V; --fit K,i0,y0,gamma to fit them anyway)")
    print(f"fit rms {fit.fit_rms_v * 1e3:.3f} mV ({fit.fit_windows} windows), validation rms "
          f"{fit.validation_rms_v * 1e3:.3f} mV ({fit.validation_windows} held-out windows)")
    print(f"derived model at y_bar = {y_bar:g} V, T = {period_s * 1e3:g} ms: "
          f"Ad = {model.ad.round(6).tolist()}, Bd = {model.bd.ravel().round(6).tolist()} "
          f"(recorded [rig]: Bd = {nominal_model.bd.ravel().round(6).tolist()}), "
          f"u_bar = {model.u_bar_v:.4f} V")
    if args.json:
        doc = {"params": fit.params, "ci95": {k: list(v) for k, v in fit.ci95.items()},
               "fit_rms_v": fit.fit_rms_v, "validation_rms_v": fit.validation_rms_v}
        _write(args.json, json.dumps(doc, indent=2) + "\n")
        print(f"maglev-rt identify: wrote {args.json}")
    if args.config_snippet:
        _write(args.config_snippet, rig_snippet(fit, args.rrd, y_bar, period_s))
        print(f"maglev-rt identify: wrote {args.config_snippet}")
    if args.plot:
        _plot(fit, args.plot, args.rrd)
        print(f"maglev-rt identify: wrote {args.plot}")
    return 0
