"""``maglev-rt tune``: compare tunings in virtual time before levitating anything.

What it does: README, "Tune it before you levitate it". Every run goes through the daemon's
own session (:func:`maglev_rt.runtime.session.build_session`) against the simulated rig, in
virtual time, in parallel processes; a combination is judged by its worst run (over the
seeds and the ``--k-scale`` factors).

Metrics (of the simulated plant's true output ``y``, during ``running``): for every step of
the profile, overshoot ``100 max(0, beyond the new level) / |step|``, settling (last entry
into +-2 % of the step, from the step), rise (10 % to 90 %); the worst step is reported.
Also the rms tracking error ``r - y``, the cycles at the slew limit (the written move
``|du|`` within 1e-9 V of ``rig.slew_v_per_s * loop.period_s``), the coil voltage's
standard deviation at rest (``u`` from 1 s after the last reference change to the end), the
largest controller move ``|du|``, the QP solve time p99, and any fault (a supervisor fault,
e.g. the sphere leaving the envelope).

Ranking (``--rank``): ``pareto`` (the default) sorts by Pareto front over (rms, overshoot,
settling): front 1 holds the combinations no other beats in all three, front 2 those beaten
only by front 1, ...; within a front, by the sum of the three metrics each normalised over
the front (0 its best, 1 its worst there), rms breaking ties. A combination with a fault
comes after every one without. ``--rank rms`` (or any single metric) is the plain sort.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hal.base import Device, Sample
from maglev_rt.config import Config, ConfigError, load_config, with_overrides
from maglev_rt.runtime.session import build_session
from maglev_rt.runtime.supervisor import RUNNING
from maglev_rt.services.recording import RecordingError, read_recording, recorded_config

#: Short grid names -> config keys.
ALIASES = {"N": "controller.prediction_horizon", "M": "controller.control_horizon",
           "rho": "controller.rho", "eta": "controller.eta"}
#: ``--sort`` choices -> metric key (smaller is better for each).
SORT_KEYS = {"rms": "rms_error_v", "overshoot": "overshoot_pct", "settling": "settling_s",
             "rise": "rise_s", "slew": "slew_cycles", "u_std": "u_std_v",
             "du": "max_abs_du_v", "qp": "qp_p99_us"}
#: The objectives of the default ranking (``--rank pareto``), in tie-break order.
PARETO_KEYS = ("rms_error_v", "overshoot_pct", "settling_s")
_SETTLE_S = 2.0  # simulated after the last step of a steps profile
_REST_S = 1.0  # the coil voltage's spread is measured from this long after the last change


class TuneError(Exception):
    """A usage problem (exit 2)."""


def add_tune_parser(sub: Any) -> None:
    """Register ``maglev-rt tune``."""
    p = sub.add_parser(
        "tune", help="compare tunings (N, M, rho, eta, ...) in virtual time, in parallel",
        description="Run the configured reference in virtual time against the simulated "
        "rig for every combination of --grid (in parallel), optionally over noise seeds and "
        "K mismatches, and print a table (overshoot, settling, rise, rms error, cycles at the "
        "slew limit, coil voltage std at rest, max |du|, QP p99, faults), worst case over "
        "the runs of a combination, ranked by --rank (default: Pareto fronts over rms, "
        "overshoot and settling); a plot "
        "of the best few responses and the [controller] snippet of the best. Without --grid: "
        "a step-response preview of the configuration.",
        epilog="example: maglev-rt tune --grid N=10,20,30 M=2,4 rho=1,10 eta=0,0.1 "
        "--seeds 3 --noise 0.01 --k-scale 0.9,1.0")
    p.add_argument("--config", metavar="PATH", help="configuration, or a recording (.rrd) "
                   "whose run to re-tune (default: ./config.toml if present, else the "
                   "built-in defaults)")
    p.add_argument("--grid", nargs="+", metavar="KEY=V1,V2", default=[],
                   help="values to combine; KEY is N, M, rho, eta or any config key such as "
                   "controller.model")
    p.add_argument("--seeds", type=int, default=1, metavar="S", help="noise seeds per "
                   "combination (default 1)")
    p.add_argument("--noise", type=float, metavar="V", help="sensor noise std, V (default: "
                   "hal.sim.noise_std_v)")
    p.add_argument("--k-scale", metavar="F1,F2", help="plant K factors to try, e.g. 0.9,1.1 "
                   "(default: hal.sim.k_scale)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds per run "
                   "(default: the profile plus 2 s)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="J",
                   help="parallel processes (default: the machine's cores)")
    p.add_argument("--rank", "--sort", dest="sort", choices=("pareto", *SORT_KEYS),
                   default="pareto", help="ranking, faults always last: pareto (default): "
                   "by Pareto front over (rms, overshoot, settling), within a front by the "
                   "sum of the three normalised over the front, rms breaking ties; or one "
                   "metric, smaller first (rms: the rms tracking error alone)")
    p.add_argument("--top", type=int, default=3, metavar="K", help="responses to plot")
    p.add_argument("--plot", metavar="OUT.png", default="tune.png", help="plot of the best "
                   "responses (default tune.png; needs matplotlib)")
    p.add_argument("--no-plot", action="store_true", help="no plot")
    p.add_argument("--snippet", metavar="OUT.toml", help="write the best combination's "
                   "config snippet")
    p.set_defaults(main=cmd_tune)


def _value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text.strip()


def parse_grid(items: list[str]) -> dict[str, list[Any]]:
    """``["N=10,20", "rho=1"]`` -> ``{"controller.prediction_horizon": [10, 20], ...}``."""
    grid: dict[str, list[Any]] = {}
    bad = []
    for it in items:
        name, sep, vals = it.partition("=")
        values = [_value(v) for v in vals.split(",") if v.strip()]
        if not sep or not name.strip() or not values:
            bad.append(it)
            continue
        grid[ALIASES.get(name.strip(), name.strip())] = values
    if bad:
        raise TuneError(f"--grid {' '.join(bad)}: expected KEY=V1,V2,... (KEY: N, M, rho, "
                        "eta or a config key)")
    return grid


_SHORT = {v: k for k, v in ALIASES.items()}


def label(combo: dict[str, Any]) -> str:
    """``N=20 M=4 rho=1`` (``current config`` when empty)."""
    return " ".join(f"{_SHORT.get(k, k)}={v}" for k, v in combo.items()) or "current config"


class TrueOutputTap(Device):
    """Passes the simulated rig through; keeps its true output at every read."""

    def __init__(self, rig: Any, capacity: int) -> None:
        self.rig = rig
        self.y_true_v = np.full(capacity, np.nan)
        self.n = 0

    def open(self) -> None:
        self.rig.open()

    def read(self, out: Sample) -> None:
        self.rig.read(out)
        if self.n < self.y_true_v.size:
            self.y_true_v[self.n] = self.rig.y_true_v
        self.n += 1

    def write(self, u_v: float) -> None:
        self.rig.write(u_v)

    def close(self) -> None:
        self.rig.close()


def profile_duration(cfg: Config) -> float:
    """Simulated time that covers the configured reference and its settling."""
    r = cfg.reference
    if r.kind == "steps":
        return r.profile[-1].t_s + _SETTLE_S
    return r.start_s + r.duration_s + 0.5


def step_table(t_s: NDArray, y_v: NDArray, r_v: NDArray) -> list[dict[str, Any]]:
    """Every reference step in the record: ``t_s`` (when), ``from_v``, ``to_v``,
    ``overshoot_pct``, ``settling_s`` (``None``: never within 2 % before the next step or
    the end), ``rise_s`` (``None``: never reached 90 %). Empty for an excitation signal
    (more than 200 changes) or no step."""
    change = np.flatnonzero(np.abs(np.diff(r_v)) > 1e-9) + 1
    if change.size == 0 or change.size > 200:
        return []
    ends = np.append(change[1:], r_v.size)
    out = []
    for a, b in zip(change, ends, strict=True):
        r0, r1 = float(r_v[a - 1]), float(r_v[a])
        step = r1 - r0
        sgn = 1.0 if step > 0 else -1.0
        y, t = y_v[a:b], t_s[a:b] - t_s[a]
        outside = np.flatnonzero(np.abs(y - r1) > 0.02 * abs(step))
        settle = (0.0 if outside.size == 0 else None if outside[-1] + 1 >= y.size
                  else float(t[outside[-1] + 1]))
        frac = sgn * (y - r0) / abs(step)
        i10, i90 = np.flatnonzero(frac >= 0.1), np.flatnonzero(frac >= 0.9)
        out.append({"t_s": float(t_s[a]), "from_v": r0, "to_v": r1,
                    "overshoot_pct": 100.0 * max(0.0, float(np.max(sgn * (y - r1)))) / abs(step),
                    "settling_s": settle,
                    "rise_s": float(t[i90[0]] - t[i10[0]]) if i10.size and i90.size else None})
    return out


def step_metrics(t_s: NDArray, y_v: NDArray, r_v: NDArray) -> dict[str, float | None]:
    """Worst overshoot (%), settling (s) and rise (s) over the steps of :func:`step_table`
    (``None`` for a step that never settles or rises, and for a record without steps)."""
    steps = step_table(t_s, y_v, r_v)
    out: dict[str, float | None] = {}
    for k in ("overshoot_pct", "settling_s", "rise_s"):
        vals = [s[k] for s in steps]
        out[k] = None if not vals or any(v is None for v in vals) else max(vals)
    return out


def run_one(cfg: Config, duration_s: float) -> dict[str, Any]:
    """One virtual-time run: its metrics and its trace (``t_s``, ``y_v``, ``r_v``)."""
    s = build_session(cfg, "virtual", duration_s)
    tap = TrueOutputTap(s.device, s.stats.capacity)
    s.loop.device = tap  # one read per cycle: row k of the stats is read k
    s.run()
    st = s.stats
    t, r = st.retained("t_s"), st.retained("r_v")
    y = tap.y_true_v[:t.size]
    run = st.retained("state") == RUNNING
    e = (r - y)[run]
    qp = st.retained("qp_us")[st.retained("qp_path") >= 0]
    out: dict[str, Any] = step_metrics(t[run], y[run], r[run])
    slew_v = cfg.rig.slew_v_per_s * cfg.loop.period_s
    du = st.retained("du_v")[run]
    out.update(
        rms_error_v=float(np.sqrt(np.mean(e ** 2))) if e.size else None,
        slew_cycles=int(np.count_nonzero(np.abs(du) >= slew_v - 1e-9)),
        u_std_v=rest_spread(t[run], st.retained("u_v")[run], r[run]),
        max_abs_du_v=float(np.max(np.abs(st.retained("du_cmd_v")))) if t.size else 0.0,
        qp_p99_us=float(np.percentile(qp, 99)) if qp.size else None,
        fault=s.supervisor.fault_reason,
        end_s=float(t[run][-1]) if run.any() else 0.0,
        trace=(t[run], y[run], r[run]))
    return out


def rest_spread(t_s: NDArray, u_v: NDArray, r_v: NDArray) -> float | None:
    """Standard deviation of ``u_v`` from :data:`_REST_S` after the last change of ``r_v``
    to the end (V; ``None`` when that stretch is shorter than 0.1 s)."""
    change = np.flatnonzero(np.abs(np.diff(r_v)) > 1e-9)
    t0 = (t_s[change[-1] + 1] if change.size else t_s[0] if t_s.size else 0.0) + _REST_S
    rest = u_v[t_s >= t0]
    return float(np.std(rest)) if rest.size and t_s[-1] - t0 >= 0.1 else None


def rank_rows(rows: list[tuple[dict[str, Any], dict[str, Any]]], by: str
              ) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """``rows`` (combination, worst-case metrics) in ranking order ``by`` (``"pareto"`` or a
    :data:`SORT_KEYS` name; the module doc), faults last; sets ``m["front"]`` with pareto.
    ``None`` (a metric that does not apply, e.g. overshoot of an excitation) counts as 0,
    ``inf`` (never settles) as worse than any number."""
    if by != "pareto":
        key = SORT_KEYS[by]
        return sorted(rows, key=lambda r: (bool(r[1]["fault"]),
                                           math.inf if r[1][key] is None else r[1][key]))
    out: list[tuple[dict[str, Any], dict[str, Any]]] = []
    for faulted in (False, True):
        left = [r for r in rows if bool(r[1]["fault"]) == faulted]
        front_no = 1
        while left:
            vec = [[0.0 if m[k] is None else float(m[k]) for k in PARETO_KEYS] for _, m in left]
            front = [i for i, a in enumerate(vec) if not any(
                all(x <= y for x, y in zip(b, a, strict=True)) and b != a for b in vec)]
            pts = [vec[i] for i in front]
            scores = {i: (vec[i].count(math.inf), _front_score(pts, vec[i]), vec[i][0])
                      for i in front}
            for i in sorted(front, key=scores.__getitem__):
                left[i][1]["front"] = front_no
                out.append(left[i])
            left = [r for i, r in enumerate(left) if i not in front]
            front_no += 1
    return out


def _front_score(front: list[list[float]], x: list[float]) -> float:
    """Sum over the objectives of ``x``'s place between the front's best (0) and worst (1)
    finite value; ``inf`` (never settles) is 1."""
    total = 0.0
    for j, v in enumerate(x):
        col = [f[j] for f in front]
        lo, top = min(col), max((c for c in col if c != math.inf), default=min(col))
        total += (0.0 if v == lo else 1.0 if v == math.inf or top == lo
                  else (v - lo) / (top - lo))
    return total


def _worst(runs: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in SORT_KEYS.values():
        vals = [r[k] for r in runs]
        # a step that never settles (None) is worse than any number, except for excitations
        if all(v is None for v in vals):
            out[k] = None
        else:
            out[k] = math.inf if any(v is None for v in vals) else max(vals)
    out["slew_cycles"] = max(r["slew_cycles"] for r in runs)
    faults = [r["fault"] for r in runs if r["fault"]]
    out["fault"] = faults[0] if faults else ""
    out["faulted_runs"] = len(faults)
    out["trace"] = runs[0]["trace"]
    return out


def _fmt(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    if v is None:
        return "-"
    if v == math.inf:
        return "never"
    return f"{v * scale:.{digits}g}"


def _plot(best: list[tuple[dict[str, Any], dict[str, Any]]], path: str) -> None:
    try:
        import matplotlib
    except ImportError as e:
        raise TuneError("the plot needs matplotlib: pip install 'maglev-rt[tools]' (or "
                        "--no-plot)") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f, ax = plt.subplots(figsize=(10, 4.5))
    for i, (combo, m) in enumerate(best):
        t, y, r = m["trace"]
        ax.plot(t, y, lw=1.2, label=f"#{i + 1} {label(combo)}")
        if i == 0:
            ax.step(t, r, "k:", where="post", lw=1.0, label="reference")
    ax.set(xlabel="t, s", ylabel="y, V", title="maglev-rt tune: best responses (simulated "
           "plant's true output; first seed and K factor)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    f.tight_layout()
    tmp = f"{path}.partial.png"
    f.savefig(tmp, dpi=110)
    plt.close(f)
    os.replace(tmp, path)


def snippet(combo: dict[str, Any]) -> str:
    """TOML setting the combination's keys (grouped by table)."""
    from maglev_rt.config.load import _literal

    tables: dict[str, list[str]] = {}
    for k, v in combo.items():
        table, _, name = k.rpartition(".")
        tables.setdefault(table, []).append(f"{name} = {_literal(v)}")
    body = "\n\n".join(f"[{t}]\n" + "\n".join(lines) for t, lines in tables.items())
    return f"# Chosen by `maglev-rt tune` ({label(combo)})\n{body}\n"


def cmd_tune(args: argparse.Namespace) -> int:
    """``maglev-rt tune``: 0 done (faults are reported in the table), 2 bad input."""
    try:
        return _tune(args)
    except (TuneError, OSError) as e:
        print(f"maglev-rt tune: {e}", file=sys.stderr)
        return 2


def _configs(args: argparse.Namespace) -> tuple[Config, list[tuple[int, dict[str, Any], Config]]]:
    src = args.config or ("config.toml" if os.path.exists("config.toml") else None)
    try:
        if src is not None and src.endswith(".rrd"):  # tune what a recorded run used
            base = recorded_config(read_recording(src))
        else:
            base = load_config(src)
    except ConfigError as e:
        raise TuneError("\n".join(str(e).splitlines())) from e
    except RecordingError as e:
        raise TuneError(str(e)) from e
    grid = parse_grid(args.grid)
    if args.seeds < 1 or args.jobs < 1 or args.top < 0:
        raise TuneError("--seeds and --jobs must be >= 1, --top >= 0")
    k_scales = ([_value(v) for v in args.k_scale.split(",") if v.strip()] if args.k_scale
                else [base.hal.sim.k_scale])
    if not all(isinstance(k, (int, float)) and k > 0 for k in k_scales):
        raise TuneError(f"--k-scale {args.k_scale}: expected positive numbers, e.g. 0.9,1.1")
    combos = [dict(zip(grid, vals, strict=True)) for vals in itertools.product(*grid.values())]
    runs: list[tuple[int, dict[str, Any], Config]] = []
    problems: list[str] = []
    fixed = {"hal.backend": "sim", "telemetry.enabled": False}
    if args.noise is not None:
        fixed["hal.sim.noise_std_v"] = args.noise
    for ci, combo in enumerate(combos):
        for seed, k in itertools.product(range(args.seeds), k_scales):
            ov = dict(combo, **fixed, **{"hal.sim.seed": base.hal.sim.seed + seed,
                                         "hal.sim.k_scale": k})
            try:
                runs.append((ci, combo, with_overrides(base, ov, f"tune {label(combo)}")))
            except ConfigError as e:
                msg = f"{label(combo)}: " + "; ".join(p.describe("").lstrip(": ")
                                                      for p in e.problems)
                if msg not in problems:
                    problems.append(msg)
                break
    if problems and not runs:
        raise TuneError("no combination is a valid configuration:\n  " + "\n  ".join(problems))
    for p in problems:
        print(f"maglev-rt tune: skipped {p}", file=sys.stderr)
    return base, runs


def _tune(args: argparse.Namespace) -> int:
    base, runs = _configs(args)
    duration = args.duration if args.duration else profile_duration(base)
    jobs = min(args.jobs, len(runs))
    print(f"maglev-rt tune: {len({ci for ci, _, _ in runs})} combination(s) x "
          f"{len(runs) // max(1, len({ci for ci, _, _ in runs}))} run(s) of {duration:g} s "
          f"simulated, {jobs} process(es)", flush=True)
    results: dict[int, tuple[dict[str, Any], list[dict[str, Any]]]] = {}
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futs = {pool.submit(run_one, cfg, duration): (ci, combo) for ci, combo, cfg in runs}
        for done, fut in enumerate(as_completed(futs), 1):
            ci, combo = futs[fut]
            results.setdefault(ci, (combo, []))[1].append(fut.result())
            sys.stderr.write(f"\r[{done:>{len(str(len(runs)))}}/{len(runs)}] "
                             f"{time.perf_counter() - t0:6.1f} s  {label(combo):<50.50}")
            sys.stderr.flush()
    sys.stderr.write("\n")
    rows = rank_rows([(combo, _worst(rs)) for combo, rs in results.values()], args.sort)
    width = max(len(label(c)) for c, _ in rows)
    pareto = args.sort == "pareto"
    print("ranked by Pareto front over (rms, overshoot, settling), within a front by their "
          "normalised sum, rms breaking ties" if pareto else
          f"sorted by {args.sort} ({SORT_KEYS[args.sort]})", "(worst case over each "
          "combination's runs; faults last)")
    print(f"{'#':>3}  {'combination':<{width}}  {'front':>5} {'rms mV':>8} {'overshoot %':>11} "
          f"{'settling s':>10} {'rise s':>7} {'slew cyc':>8} {'u std mV':>8} {'max|du| V':>9} "
          f"{'QP p99 us':>9}  fault")
    for i, (combo, m) in enumerate(rows, 1):
        fault = (f"{m['faulted_runs']} run(s): {m['fault']}" if m["fault"] else "-")
        print(f"{i:>3}  {label(combo):<{width}}  {m.get('front', '-'):>5} "
              f"{_fmt(m['rms_error_v'], 1e3):>8} {_fmt(m['overshoot_pct']):>11} "
              f"{_fmt(m['settling_s']):>10} {_fmt(m['rise_s']):>7} {m['slew_cycles']:>8} "
              f"{_fmt(m['u_std_v'], 1e3):>8} {_fmt(m['max_abs_du_v']):>9} "
              f"{_fmt(m['qp_p99_us']):>9}  {fault}")
    best_combo = rows[0][0]
    if best_combo:
        text = snippet(best_combo)
        print("\nbest:\n" + text, end="")
        if args.snippet:
            with open(args.snippet, "w") as f:
                f.write(text)
            print(f"maglev-rt tune: wrote {args.snippet}")
    if not args.no_plot and args.top > 0:
        _plot(rows[:args.top], args.plot)
        print(f"maglev-rt tune: wrote {args.plot}")
    return 0
