"""Rules that relate several configuration keys, run after every key was parsed.

A rule is a small function of the whole :class:`~maglev_rt.config.schema.Config` that yields
:class:`~maglev_rt.config.schema.ConfigProblem` values; :func:`_rule` registers it with the
keys it reads. :func:`_cross_checks` (called by :func:`maglev_rt.config.parse_config`) runs
the rules in registration order, each only when every key it reads was itself valid, so one
mistake gives one message. A key that constrains another key adds one rule here.

The module is one piece (over 450 lines) because it is the single validation that
``check-config`` and ``run`` share: the cross-key rules and, at the end, what a run's paths
and arguments need from the machine, checked before anything opens.
"""

from __future__ import annotations

import functools
import math
import operator
import os
import stat
import tempfile
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from maglev_rt.config.schema import STOP_PART_S, Config, ConfigProblem, _problem, _show
from maglev_rt.control.plant import PAPER_PERIOD_S, PAPER_Y_BAR_V, equilibrium_u_v, prediction_model
from maglev_rt.control.scheduled import schedule_points

Rule = Callable[[Config], Iterator[ConfigProblem]]
_RULES: list[tuple[tuple[str, ...], Rule]] = []


def _rule(*reads: str) -> Callable[[Rule], Rule]:
    """Register a rule relating several keys; it runs only when every key it reads was valid."""
    def register(fn: Rule) -> Rule:
        _RULES.append((reads, fn))
        return fn
    return register


def _touches(path: str, reads: tuple[str, ...], items: bool = True) -> bool:
    """Whether a problem at ``path`` concerns a key the rule reads (or a key inside it).

    ``items=False`` ignores problems inside array elements: a rule's problem on one step's
    ``t_s`` does not stop the rule checking every step's ``r_v``, whereas a parse problem in
    a step leaves the whole array unusable.
    """
    prefixes = tuple(r + sep for r in reads for sep in (".", "[") if items or sep == ".")
    if path in reads or path.startswith(prefixes):
        return True
    # a whole table that was not a table (``controller = 3``) covers every key in it
    return any(r.startswith((path + ".", path + "[")) for r in reads)


_OPS: dict[str, Callable[[float, float], bool]] = {"<": operator.lt, "<=": operator.le,
                                                   ">": operator.gt, ">=": operator.ge}


def _get(c: Any, path: str) -> Any:
    return functools.reduce(getattr, path.split("."), c)


def _scaled(path: str, op: str, bound: Callable[[Config], float], formula: str,
            why: str = "") -> Rule:
    """The rule ``path op bound(c)``; a problem shows ``formula``, its value and ``why``."""
    def rule(c: Any) -> Iterator[ConfigProblem]:
        v, b = _get(c, path), bound(c)
        if not _OPS[op](v, b):
            yield _problem(path, v, f"{op} {formula} ({_show(b)})",
                           f"must be {op} {formula} ({_show(b)})" + (f": {why}" if why else ""))
    return rule


def _compare(path: str, op: str, other: str) -> None:
    """Register the rule ``path op other`` (``op`` one of ``<``, ``<=``, ``>``)."""
    _rule(path, other)(_scaled(path, op, lambda c: _get(c, other), other))


_compare("controller.control_horizon", "<=", "controller.prediction_horizon")
_compare("rig.u_min_v", "<", "rig.u_max_v")
_compare("controller.y_min_v", "<", "controller.y_max_v")
_compare("safety.sensor_min_v", "<", "safety.sensor_max_v")


@_rule("estimator.kind", "hal.backend")
def _oracle_needs_sim(c: Config) -> Iterator[ConfigProblem]:
    if c.estimator.kind == "oracle" and c.hal.backend != "sim":
        yield _problem("estimator.kind", "oracle", "\"derivative\" or \"kalman\" with a real"
                       " rig (the oracle reads the simulated plant's true state)")


_compare("safety.y_min_v", "<", "safety.y_max_v")
_compare("hal.sim.sensor_min_v", "<", "hal.sim.sensor_max_v")
_compare("hal.daq.ao_min_v", "<", "hal.daq.ao_max_v")


def _inside(path: str, v: float, lo: float, hi: float, what: str) -> Iterator[ConfigProblem]:
    if not lo <= v <= hi:
        yield _problem(path, v, f"within {what} [{_show(lo)}, {_show(hi)}]")


def _ylim(c: Config) -> tuple[float, float, str]:
    k = c.controller
    return k.y_min_v, k.y_max_v, "the controller's output limits controller.y_min_v..y_max_v"


def _env(c: Config) -> tuple[float, float, str]:
    s = c.safety
    return s.y_min_v, s.y_max_v, "the safety envelope safety.y_min_v..y_max_v"


@_rule("reference.profile")
def _profile_times(c: Config) -> Iterator[ConfigProblem]:
    steps = c.reference.profile
    if steps[0].t_s != 0.0:
        yield _problem("reference.profile[0].t_s", steps[0].t_s, "0",
                       "must be 0 (the reference must be defined from the start)")
    for i in range(1, len(steps)):
        if steps[i].t_s <= steps[i - 1].t_s:
            yield _problem(f"reference.profile[{i}].t_s", steps[i].t_s,
                           f"> reference.profile[{i - 1}].t_s ({_show(steps[i - 1].t_s)})",
                           f"must be > reference.profile[{i - 1}].t_s ({_show(steps[i - 1].t_s)})"
                           " (steps strictly increasing in time)")


@_rule("reference.profile", "reference.repeat", "reference.kind")
def _profile_repeat(c: Config) -> Iterator[ConfigProblem]:
    if c.reference.kind == "steps" and c.reference.repeat and len(c.reference.profile) < 2:
        yield _problem("reference.repeat", True, "false with a single step",
                       "a repeated profile needs at least two steps (the last one ends the"
                       " cycle)")


def _setpoint_range(c: Config) -> tuple[float, float, str]:
    """Where a reference may go: the safety envelope, less ``safety.setpoint_margin_v``."""
    s = c.safety
    margin = s.setpoint_margin_v
    if margin:
        return (s.y_min_v + margin, s.y_max_v - margin,
                f"the safety envelope less safety.setpoint_margin_v ({_show(margin)})")
    return _env(c)


def _profile_within(rng: Callable[[Config], tuple[float, float, str]]) -> Rule:
    def rule(c: Any) -> Iterator[ConfigProblem]:
        if c.reference.kind == "steps":  # else the profile is not used
            for i, s in enumerate(c.reference.profile):
                yield from _inside(f"reference.profile[{i}].r_v", s.r_v, *rng(c))
    return rule


_rule("reference.profile", "reference.kind", "controller.y_min_v",
      "controller.y_max_v")(_profile_within(_ylim))
_rule("reference.profile", "reference.kind", "safety")(_profile_within(_setpoint_range))


def setpoint_range(c: Config) -> tuple[float, float]:
    """Where a setpoint may be, V (``ctl setpoint``, and every reference of the profile):
    inside the controller's output limits (the QP's own; a setpoint may sit on them, as in
    the paper's section 5.2), and ``safety.setpoint_margin_v`` inside the safety envelope
    (leaving it is a fault)."""
    lo, hi, _ = _setpoint_range(c)
    k = c.controller
    return max(k.y_min_v, lo), min(k.y_max_v, hi)


@_rule("reference.kind", "reference.operating_point_v", "reference.amplitude_v", "safety",
       "controller.y_min_v", "controller.y_max_v")
def _excitation_in_limits(c: Config) -> Iterator[ConfigProblem]:
    r = c.reference
    if r.kind == "steps":
        return
    for lo, hi, what in (_setpoint_range(c), _ylim(c)):
        for sign, v in (("-", r.operating_point_v - r.amplitude_v),
                        ("+", r.operating_point_v + r.amplitude_v)):
            if not lo <= v <= hi:
                yield _problem("reference.amplitude_v", r.amplitude_v, f"within {what}",
                               f"puts operating_point_v {sign} amplitude_v = {_show(v)} V"
                               f" outside {what} [{_show(lo)}, {_show(hi)}]")
                return


@_rule("reference.kind", "reference.band_hz", "reference.frequency_hz", "loop.period_s")
def _excitation_band(c: Config) -> Iterator[ConfigProblem]:
    r = c.reference
    nyquist = 0.5 / c.loop.period_s
    if r.kind in ("prbs", "chirp") and r.band_hz[1] >= nyquist:
        yield _problem("reference.band_hz", r.band_hz, f"below the Nyquist frequency"
                       f" ({_show(nyquist)} Hz)", f"must end below the Nyquist frequency"
                       f" 1/(2 loop.period_s) = {_show(nyquist)} Hz")
    if r.kind == "sine" and r.frequency_hz >= nyquist:
        yield _problem("reference.frequency_hz", r.frequency_hz, f"< {_show(nyquist)}"
                       " (the Nyquist frequency 1/(2 loop.period_s))")


@_rule("controller.model", "controller.y_bar_v", "loop.period_s")
def _paper_model(c: Config) -> Iterator[ConfigProblem]:
    if c.controller.model != "paper":
        return
    why = ("with model = \"paper\" (eq. 18 exists only at y_bar = 0 V and T = 5 ms);"
           " for anything else use model = \"derived\"")
    for path, want in (("controller.y_bar_v", PAPER_Y_BAR_V), ("loop.period_s", PAPER_PERIOD_S)):
        if abs(_get(c, path) - want) > 1e-12:
            yield _problem(path, _get(c, path), _show(want), f"must be {_show(want)} {why}")


@_rule("controller.y_bar_v", "controller.y_min_v", "controller.y_max_v", "rig")
def _operating_point(c: Config) -> Iterator[ConfigProblem]:
    y_bar, rig = c.controller.y_bar_v, c.rig
    if y_bar <= rig.y0_v:
        yield _problem("controller.y_bar_v", y_bar, f"> rig.y0_v ({_show(rig.y0_v)})",
                       f"must be > rig.y0_v ({_show(rig.y0_v)}), the reading at zero gap")
        return
    yield from _inside("controller.y_bar_v", y_bar, *_ylim(c))
    u_bar = equilibrium_u_v(rig.plant_params(), y_bar)
    if not rig.u_min_v <= u_bar <= rig.u_max_v:
        yield _problem("controller.y_bar_v", y_bar, "a position the driver can hold",
                       f"needs u = {u_bar:.3g} V to hold the sphere (eq. 4), outside"
                       f" [rig.u_min_v, rig.u_max_v] = [{_show(rig.u_min_v)},"
                       f" {_show(rig.u_max_v)}]")


@_rule("controller.model", "controller.schedule_spacing_v", "controller.y_min_v",
       "controller.y_max_v", "safety.y_min_v", "safety.y_max_v", "rig")
def _schedule(c: Config) -> Iterator[ConfigProblem]:
    if c.controller.model != "scheduled":
        return
    lo = max(c.controller.y_min_v, c.safety.y_min_v)
    hi = min(c.controller.y_max_v, c.safety.y_max_v)
    spacing, rig = c.controller.schedule_spacing_v, c.rig
    if lo <= rig.y0_v:
        yield _problem("safety.y_min_v", c.safety.y_min_v, f"> rig.y0_v ({_show(rig.y0_v)})"
                       " with model = \"scheduled\" (a bank point at zero gap)")
        return
    if spacing > hi - lo:
        yield _problem("controller.schedule_spacing_v", spacing,
                       f"<= the width of the envelope within the output limits ({_show(hi - lo)})")
        return
    least = (hi - lo) / (MAX_BANK_MODELS - 1)
    if spacing < least:
        yield _problem("controller.schedule_spacing_v", spacing, f">= {_show(least)}",
                       f"must be >= {_show(least)} (the envelope within the output limits /"
                       f" {MAX_BANK_MODELS - 1}): at most {MAX_BANK_MODELS} models in the bank,"
                       " each a whole MPC with its own QP, built at start")
        return
    p = rig.plant_params()
    for y in schedule_points(lo, hi, spacing):
        u_bar = equilibrium_u_v(p, float(y))
        if not rig.u_min_v <= u_bar <= rig.u_max_v:
            yield _problem("controller.schedule_spacing_v", spacing, "a bank the driver can hold",
                           f"gives an operating point y = {float(y):.3g} V that needs u ="
                           f" {u_bar:.3g} V (eq. 4), outside [rig.u_min_v, rig.u_max_v]; narrow"
                           " the safety envelope")
            return


#: Most models of a scheduled bank (``controller.schedule_spacing_v``).
MAX_BANK_MODELS = 64
#: Largest growth lam^N of the model's unstable mode over the horizon with prediction =
#: "plain": beyond it runs fault or the solver's setup finds the Hessian singular.
MAX_PLAIN_GROWTH = 2000.0


def _plain_max_horizon(c: Config) -> float:
    """Longest prediction horizon of prediction = "plain" (inf: no limit, "conditioned" or
    a single move): ln(MAX_PLAIN_GROWTH) / ln(lam), lam the largest unstable eigenvalue of
    the model (of the bank's models, scheduled)."""
    k, s = c.controller, c.safety
    if k.prediction != "plain" or k.control_horizon == 1:
        return math.inf
    ys = [k.y_bar_v] if k.model != "scheduled" else schedule_points(
        max(k.y_min_v, s.y_min_v), min(k.y_max_v, s.y_max_v), k.schedule_spacing_v)
    model = "paper" if k.model == "paper" else "derived"
    lam = max(np.abs(np.linalg.eigvals(prediction_model(c.rig.plant_params(), float(y),
                                                        c.loop.period_s, model).ad)).max()
              for y in ys)
    return math.floor(math.log(MAX_PLAIN_GROWTH) / math.log(lam)) if lam > 1.0 else math.inf


#: Bounds of a key by other keys, each one rule: (key, op, the bound at a Config, the keys
#: it reads, the bound as a formula, why). tests/test_config_bounds.py drives keys to them.
SCALED_BOUNDS: tuple[tuple[str, str, Callable[[Config], float], tuple[str, ...], str, str],
                     ...] = (
    ("hal.sim.max_step_s", ">=", lambda c: c.loop.period_s / 10000, ("loop.period_s",),
     "loop.period_s / 10000", "at most 10000 integration sub-steps per period keep the"
     " simulated rig a small part of a cycle"),
    ("safety.stuck_samples", "<=", lambda c: 1.0 / c.loop.period_s, ("loop.period_s",),
     "1 s / loop.period_s", "a stuck sensor must be found within 1 s (the model's response"
     " over that many samples is computed at start)"),
    ("safety.implausible_window_samples", "<=", lambda c: 1.0 / c.loop.period_s,
     ("loop.period_s",), "1 s / loop.period_s", "an implausible reading must be found"
     " within 1 s (the window keeps that many samples)"),
    ("rig.slew_v_per_s", ">=", lambda c: (c.rig.u_max_v - c.rig.u_min_v) / STOP_PART_S,
     ("rig.u_min_v", "rig.u_max_v"), f"(rig.u_max_v - rig.u_min_v) / {STOP_PART_S:g} s",
     "the ramp to the safe value ends within 5 s, so a stop ends within 15 s, inside the"
     " service unit's TimeoutStopSec = 20 s"),
    ("safety.landing_rate_v_per_s", ">=", lambda c: (c.safety.y_max_v - c.safety.y_min_v)
     / STOP_PART_S, ("safety.y_min_v", "safety.y_max_v"),
     f"(safety.y_max_v - safety.y_min_v) / {STOP_PART_S:g} s", "a landing from anywhere in"
     " the envelope travels within 5 s, so a stop ends within 15 s, inside the service"
     " unit's TimeoutStopSec = 20 s"),
    ("controller.prediction_horizon", "<=", _plain_max_horizon,
     ("controller", "loop.period_s", "rig", "safety"), "ln(2000) / ln(lam)", "with"
     " prediction = \"plain\", lam the model's unstable eigenvalue (growth per sample):"
     " beyond lam^N = 2000 the plain Hessian loses the optimum to rounding (runs fault or"
     " the solver finds it singular); prediction = \"conditioned\" has no such limit"),
)


for _path, _op, _bound, _reads, _formula, _why in SCALED_BOUNDS:
    _rule(_path, *_reads)(_scaled(_path, _op, _bound, _formula, _why))


def _within(path: str, rng: Callable[[Config], tuple[float, float, str]], *reads: str) -> None:
    """Register the rule ``path`` within ``rng(c)`` (lowest, highest, what they are)."""
    _rule(path, *reads)(lambda c: _inside(path, _get(c, path), *rng(c)))


_within("safety.safe_u_v", lambda c: (c.rig.u_min_v, c.rig.u_max_v, "the driver's range"
                                      " rig.u_min_v..u_max_v"), "rig.u_min_v", "rig.u_max_v")
_within("safety.landing_y_v", _env, "safety.y_min_v", "safety.y_max_v")
_within("safety.landing_y_v", _ylim, "controller.y_min_v", "controller.y_max_v")


@_rule("hal.sim.floor_y_v", "hal.sim.initial_y_v", "rig.y0_v")
def _sim_positions(c: Config) -> Iterator[ConfigProblem]:
    s, y0 = c.hal.sim, c.rig.y0_v
    if s.floor_y_v <= y0:
        yield _problem("hal.sim.floor_y_v", s.floor_y_v, f"> rig.y0_v ({_show(y0)})")
    elif not y0 < s.initial_y_v <= s.floor_y_v:
        yield _problem("hal.sim.initial_y_v", s.initial_y_v,
                       f"> rig.y0_v ({_show(y0)}) and <= hal.sim.floor_y_v"
                       f" ({_show(s.floor_y_v)})")


_compare("loop.spin_s", "<", "loop.period_s")
_compare("deadline.qp_budget_fraction", "<=", "deadline.compute_budget_fraction")
_compare("safety.stale_timeout_s", ">", "loop.period_s")


@_rule("hal.backend", "hal.serial", "hal.can", "loop.period_s")
def _link_timing(c: Config) -> Iterator[ConfigProblem]:
    """Only the chosen backend's timeouts are held against the period."""
    if c.hal.backend not in ("serial", "can"):
        return
    opts = c.hal.serial if c.hal.backend == "serial" else c.hal.can
    prefix, period = f"hal.{c.hal.backend}", c.loop.period_s
    for name in ("read_timeout_s", "write_timeout_s"):
        v = getattr(opts, name, None)
        if v is not None and v >= period:
            yield _problem(f"{prefix}.{name}", v, f"< loop.period_s ({_show(period)})")
    if opts.rig_watchdog_s <= period:
        yield _problem(f"{prefix}.rig_watchdog_s", opts.rig_watchdog_s,
                       f"> loop.period_s ({_show(period)})")


@_rule("hal.backend", "hal.daq", "rig.u_min_v", "rig.u_max_v")  # safety.safe_u_v is inside
def _daq_span(c: Config) -> Iterator[ConfigProblem]:
    d, rig = c.hal.daq, c.rig
    if c.hal.backend != "daq":
        return
    lo, hi = sorted((d.ao_gain * rig.u_min_v + d.ao_offset_v,
                     d.ao_gain * rig.u_max_v + d.ao_offset_v))
    if lo < d.ao_min_v or hi > d.ao_max_v:
        yield _problem("hal.daq.ao_offset_v", d.ao_offset_v,
                       "an offset (with hal.daq.ao_gain) that maps [rig.u_min_v, rig.u_max_v] into"
                       " [hal.daq.ao_min_v, hal.daq.ao_max_v]",
                       f"maps [rig.u_min_v, rig.u_max_v] to [{_show(lo)}, {_show(hi)}] V,"
                       f" outside the card's [{_show(d.ao_min_v)}, {_show(d.ao_max_v)}] V")


def offset_free_warning(c: Config) -> str | None:
    """Why ``c`` is not offset-free, naming the fix, or ``None``: without integral action
    (``controller.eta = 0``) and without the Kalman filter's disturbance state, a constant
    mismatch of the rig (its K, i0 or sensor offset) leaves a steady-state error (issue 25:
    0.6 V for K x 0.9). ``check-config`` prints it as a warning (the paper's sections
    5.1-5.4 run such configurations on purpose)."""
    e = c.estimator
    if c.controller.eta > 0.0 or (e.kind == "kalman" and e.disturbance):
        return None
    what = ("estimator.disturbance = false" if e.kind == "kalman"
            else f"estimator.kind = \"{e.kind}\"")
    return (f"not offset-free: with {what} and controller.eta = 0 a constant mismatch of the"
            " rig (its magnet's K, the driver's i0, the sensor's offset) leaves a steady-state"
            " error; set estimator.kind = \"kalman\" with estimator.disturbance = true (the"
            " default), or controller.eta > 0 (integral action)")


@_rule("telemetry.ring_capacity", "telemetry.drain_interval_s", "loop.period_s")
def _ring(c: Config) -> Iterator[ConfigProblem]:
    t = c.telemetry
    need = 2 * math.ceil(t.drain_interval_s / c.loop.period_s)
    if t.ring_capacity < need:
        yield _problem("telemetry.ring_capacity", t.ring_capacity, f">= {need}",
                       f"must be >= {need} (two drain intervals of rows, so none is lost)")


def _cross_checks(cfg: Config, found: list[ConfigProblem]) -> None:
    """Run the rules in order, appending to ``found``; a rule is skipped when a key it reads
    already has a problem (also one found by an earlier rule: inverted limits are reported
    once, not again by every rule that uses them)."""
    parsed = len(found)
    for reads, fn in _RULES:
        if not any(_touches(p.path, reads, i < parsed) for i, p in enumerate(found)):
            found.extend(fn(cfg))


@_rule("loop.clock_source", "hal.backend")
def _clock_source(c: Config) -> Iterator[ConfigProblem]:
    if c.loop.clock_source == "rig" and c.hal.backend not in RIG_CLOCK_BACKENDS:
        yield _problem("loop.clock_source", c.loop.clock_source,
                       "\"host\" or \"auto\" with hal.backend = " + _show(c.hal.backend),
                       f"the rig clock needs a rig that sends samples on its own clock "
                       f"(hal.backend = \"serial\" or \"can\"), not {_show(c.hal.backend)}")


_compare("loop.rig_lead_s", "<", "loop.period_s")


#: Backends whose rig paces the loop with ``loop.clock_source = "auto"`` (or "rig").
RIG_CLOCK_BACKENDS = ("serial", "can")


def resolved_clock_source(c: Config) -> str:
    """``"rig"`` or ``"host"``: what paces the loop with this configuration."""
    if c.loop.clock_source == "auto":
        return "rig" if c.hal.backend in RIG_CLOCK_BACKENDS else "host"
    return c.loop.clock_source


# --------------------------------------------------------------------------- before a run
# What the configuration's paths and `maglev-rt run`'s arguments need from the machine,
# checked by `check-config` and `run` alike before anything is opened or created.

#: Longest ``--duration`` accepted, s (30 days); a run without a duration has no limit.
MAX_DURATION_S = 30 * 86400.0


def _dir_problem(d: str) -> str | None:
    """Why files cannot be created in directory ``d`` (missing directories are created
    with their parents, so the first existing ancestor must be a directory that takes a
    new entry: probed by creating and removing an empty directory there, which also
    catches read-only and pseudo file systems); ``None`` when they can."""
    if "\0" in d:
        return "a path without NUL bytes"
    p = os.path.abspath(d or ".")
    while not os.path.lexists(p):
        p = os.path.dirname(p)
    if not os.path.isdir(p):
        return f"a path whose directories can be created ({p} is not a directory)"
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".maglev-rt-probe-", dir=p))
    except OSError as e:
        return f"a path whose directories can be created ({p}: {e.strerror or e})"
    return None


def _file_problem(path: str) -> str | None:
    """Why ``path`` cannot be written as a file (its directory is created when missing)."""
    if "\0" in path:
        return "a path without NUL bytes"
    if not path.strip():
        return "a file path"
    if os.path.isdir(path):
        return "a file path, not a directory"
    if os.path.lexists(path) and not os.access(path, os.W_OK):
        return "a writable file"
    return _dir_problem(os.path.dirname(os.path.abspath(path)))


def config_path_problems(cfg: Config, record_dir: bool = True) -> list[ConfigProblem]:
    """The configuration's paths against the machine: the control socket's directory must
    exist, the recordings' directory must be creatable (when a recording is written)."""
    out: list[ConfigProblem] = []
    sp = cfg.control.socket_path
    if sp:
        parent = os.path.dirname(os.path.abspath(sp))
        if not os.path.isdir(parent):
            out.append(_problem("control.socket_path", sp, "a path in an existing directory",
                                f"must be in an existing directory ({parent} is not one)"))
        elif os.path.lexists(sp) and not stat.S_ISSOCK(os.lstat(sp).st_mode):
            out.append(_problem("control.socket_path", sp, "a free path or a socket",
                                "exists and is not a socket (the daemon replaces only a"
                                " stale socket, never a file or a directory)"))
    t = cfg.telemetry
    if record_dir and t.enabled and t.record:
        why = _dir_problem(t.record_dir)
        if why:
            out.append(_problem("telemetry.record_dir", t.record_dir, why))
    return out


def parse_duration(text: str | None) -> tuple[float | None, str | None]:
    """``--duration``: a finite number > 0 and <= :data:`MAX_DURATION_S`; ``(value, why)``."""
    if text is None:
        return None, None
    try:
        v = float(text)
    except ValueError:
        return None, "a number of seconds"
    if not math.isfinite(v) or not 0 < v <= MAX_DURATION_S:
        return None, (f"a finite number of seconds > 0 and <= {MAX_DURATION_S:g} (30 days; "
                      "leave --duration out to run until stopped)")
    return v, None


def run_problems(cfg: Config, *, clock: str = "real", duration: str | None = None,
                 record: str | None = None, no_record: bool = False,
                 stats_json: str | None = None) -> list[ConfigProblem]:
    """Every problem of ``maglev-rt run``'s arguments with this configuration (paths are
    ``--duration`` etc.), and of the configuration's paths (:func:`config_path_problems`)."""
    out = config_path_problems(cfg, record_dir=record is None and not no_record)
    if parse_duration(duration)[1]:
        out.append(_problem("--duration", duration, str(parse_duration(duration)[1])))
    if clock == "virtual" and cfg.hal.backend != "sim":
        out.append(_problem("--clock", clock, "real with a real rig",
                            "virtual needs the simulated rig (hal.backend = \"sim\"); the"
                            f" configured backend is {cfg.hal.backend!r}"))
    for flag, path in (("--record", record), ("--stats-json", stats_json)):
        why = None if path is None else _file_problem(path)
        if why:
            out.append(_problem(flag, path, why))
    return out
