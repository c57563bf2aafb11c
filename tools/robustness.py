"""The configuration over the mismatch box: ``python -m tools.robustness``.

A real rig is never the model: its magnet constant ``K``, its driver's bias current ``i0``
and its sensor's calibration are off by percents, its sensor is noisy and its driver or link
may add a period of delay. This runs a configuration (default: the built-in defaults)
against the simulated rig over that box, in combination, in virtual time and in parallel
processes, through the daemon's own session (:func:`maglev_rt.runtime.session.build_session`)
and prints one table row per scenario: the worst rms tracking error and overshoot, the
cycles at the slew limit, the faults and the landings completed (docs/robustness.md).

The box (:data:`BOX`): ``hal.sim.k_scale`` 0.8..1.2, ``i0_scale`` 0.9..1.1, ``sensor_gain``
0.95..1.05, ``sensor_offset_v`` -0.1..0.1 V, ``noise_std_v`` 0..0.02 V, ``input_delay_s`` 0..1
period; its 64 corners plus ``--draws`` seeded uniform draws inside it.

The scenarios (:data:`SCENARIOS`), each from rest on the support, lifted and captured at
the first reference (the daemon's own start), then: ``profile`` (the configured reference
profile, then a stop), ``edge-low`` and ``edge-high`` (from 0 V a step to the lowest /
highest setpoint the daemon accepts, :func:`maglev_rt.config.rules.setpoint_range`, held
2 s, then a stop from there). Where the driver's largest current cannot hold the sphere at
its support (:func:`can_lift`: e.g. ``K`` 20 % weak with the simulated support at 2.5 V)
no controller can lift it: those runs are counted apart and must end in the capture's
fault. With ``--held`` the three scenarios also run there, started with the sphere held at
0 V by the plant's own equilibrium input (``hal.sim.start_input = "plant"``: let go by hand
with ``safety.start = "wait"``'s situation, or a daemon restarted under a flying sphere).

Metrics, during ``running``, of the sensor's noise-free reading (``sensor_gain * y +
sensor_offset_v``: the controller's own frame, so a sensor offset is not counted as a
tracking error) against the profile's steps (not the rate-limited reference the controller
tracks): rms of ``r - y``; overshoot of the worst step
(:func:`maglev_rt.services.tune.step_metrics`); cycles whose written move is the full slew
step; any fault; whether the stop landed (``landed at`` before the ramp).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from typing import Any

import numpy as np

from hal.base import Sample
from maglev_rt.config import Config, ConfigError, load_config, with_overrides
from maglev_rt.config.rules import setpoint_range
from maglev_rt.runtime.reference import make_reference
from maglev_rt.runtime.session import build_session
from maglev_rt.runtime.supervisor import RUNNING
from maglev_rt.services.tune import TrueOutputTap, TuneError, parse_grid, step_metrics

#: The mismatch box: config key -> (low, high); ``None`` high: one loop period.
BOX: dict[str, tuple[float, float | None]] = {
    "hal.sim.k_scale": (0.8, 1.2),
    "hal.sim.i0_scale": (0.9, 1.1),
    "hal.sim.sensor_gain": (0.95, 1.05),
    "hal.sim.sensor_offset_v": (-0.1, 0.1),
    "hal.sim.noise_std_v": (0.0, 0.02),
    "hal.sim.input_delay_s": (0.0, None),
}
#: Scenario names, in table order.
SCENARIOS = ("profile", "edge-low", "edge-high")
_HOLD_S = 2.0  # an edge scenario holds its setpoint this long before the stop
_AFTER_S = 2.0  # a profile runs this long after its last step


def box_bounds(cfg: Config) -> dict[str, tuple[float, float]]:
    """:data:`BOX` with one period for the delay's upper end."""
    return {k: (lo, cfg.loop.period_s if hi is None else hi) for k, (lo, hi) in BOX.items()}


def box_points(cfg: Config, draws: int, seed: int, quick: bool = False
               ) -> list[dict[str, float]]:
    """The corners of the box (``quick``: 16 of them), then ``draws`` uniform draws."""
    bounds = box_bounds(cfg)
    keys = list(bounds)
    if quick:  # both ends of K and i0, everything else at both ends together
        pts = []
        for k, i, rest in itertools.product((0, 1), (0, 1), (0, 1)):
            for noise_delay in (0, 1):
                idx = {keys[0]: k, keys[1]: i, keys[2]: rest, keys[3]: 1 - rest,
                       keys[4]: noise_delay, keys[5]: noise_delay}
                pts.append({key: bounds[key][idx[key]] for key in keys})
    else:
        pts = [{key: bounds[key][b] for key, b in zip(keys, bits, strict=True)}
               for bits in itertools.product((0, 1), repeat=len(keys))]
    rng = np.random.default_rng(seed)
    for _ in range(draws):
        pts.append({key: float(rng.uniform(*bounds[key])) for key in keys})
    return pts


def scenario_config(base: Config, name: str, point: dict[str, float], seed: int,
                    held: bool = False) -> Config:
    """The configuration of one run: ``base`` on the mismatched rig, started on its support
    (``held``: at 0 V by the plant's own equilibrium input)."""
    ov: dict[str, Any] = {"hal.backend": "sim", "telemetry.enabled": False,
                          "hal.sim.initial_y_v": 0.0 if held else base.hal.sim.floor_y_v,
                          "hal.sim.start_input": "plant" if held else "model",
                          "safety.start": "capture", "hal.sim.seed": seed, **point}
    if name in SCENARIOS[1:]:
        lo, hi = setpoint_range(base)
        ov.update({"reference.kind": "steps", "reference.repeat": False, "reference.profile": [
            {"t_s": 0.0, "r_v": 0.0}, {"t_s": 1.0, "r_v": lo if name == "edge-low" else hi}]})
    return with_overrides(base, ov, f"robustness {name}")


def can_lift(cfg: Config) -> bool:
    """Whether the simulated driver's largest current holds the sphere at its support
    (``m g h^2 <= K i_max^2``; else no controller lifts it)."""
    rig, sim = cfg.rig, cfg.hal.sim
    gap_m = (sim.floor_y_v - rig.y0_v) / rig.gamma_v_per_m
    i_max = rig.rho_i_a_per_v * rig.u_max_v + rig.i0_a * sim.i0_scale
    return rig.k_n_m2_per_a2 * sim.k_scale * i_max ** 2 >= rig.m_kg * rig.g_m_per_s2 * gap_m ** 2


def duration_s(cfg: Config) -> float:
    """Simulated time of a run up to its stop: the capture (from the support to the first
    reference at the capture rate, and 1.5 s), then the profile and 2 s."""
    r = cfg.reference
    r0 = r.profile[0].r_v if r.kind == "steps" else r.operating_point_v
    capture = abs(cfg.hal.sim.floor_y_v - r0) / cfg.safety.capture_rate_v_per_s + 1.5
    if r.kind == "steps":
        return capture + r.profile[-1].t_s + (_HOLD_S if len(r.profile) == 2 else _AFTER_S)
    return capture + r.start_s + r.duration_s + 0.5


class CleanOutputTap(TrueOutputTap):
    """:class:`~maglev_rt.services.tune.TrueOutputTap` keeping the sensor's noise-free
    reading (the controller's frame) instead of the model's true output."""

    def read(self, out: Sample) -> None:
        self.rig.read(out)
        if self.n < self.y_true_v.size:
            self.y_true_v[self.n] = self.rig.y_clean_v
        self.n += 1


def run_one(cfg: Config, duration: float) -> dict[str, Any]:
    """One run: its metrics (module docstring)."""
    s = build_session(cfg, "virtual", duration)
    tap = CleanOutputTap(s.device, s.stats.capacity)
    s.loop.device = tap  # one read per cycle: row k of the stats is read k
    s.run()
    st = s.stats
    t, r, state = st.retained("t_s"), st.retained("r_v"), st.retained("state")
    y = tap.y_true_v[:t.size]
    run = state == RUNNING
    if run.any():  # judged against the profile's steps, not the rate-limited reference
        raw = make_reference(replace(cfg.reference, rate_limit_v_per_s=0.0), cfg.loop.period_s)
        t0 = t[run][0]
        r = r.copy()
        r[run] = [raw.value(x - t0) for x in t[run]]
    e = (r - y)[run]
    slew = cfg.rig.slew_v_per_s * cfg.loop.period_s
    du = st.retained("du_v")[run]
    steps = step_metrics(t[run], y[run], r[run])
    events = [e.reason for e in s.supervisor.events]
    return {
        "rms_v": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
        "overshoot_pct": steps["overshoot_pct"],
        "slew_cycles": int(np.sum(np.abs(du) >= slew - 1e-9)),
        "running_cycles": int(run.sum()),
        "fault": s.supervisor.fault_reason,
        "landed": any(x.startswith("landed at") for x in events),
        "captured": any(x.startswith("captured at") for x in events),
        "final_state": int(s.supervisor.state),
        "can_lift": can_lift(cfg),
        "held": cfg.hal.sim.initial_y_v != cfg.hal.sim.floor_y_v,
    }


def run_box(base: Config, points: list[dict[str, float]], workers: int, seed: int,
            progress: bool = True, held: bool = False
            ) -> list[tuple[str, dict[str, float], dict[str, Any]]]:
    """Every scenario at every point, in ``workers`` processes: ``(scenario, point,
    metrics)`` in submission order; ``held``: also the scenarios held at 0 V where the
    sphere cannot be lifted."""
    jobs = []
    for i, point in enumerate(points):
        for name in SCENARIOS:
            cfg = scenario_config(base, name, point, seed + i)
            jobs.append((name, point, cfg, duration_s(cfg)))
            if held and not can_lift(cfg):
                cfg = scenario_config(base, name, point, seed + i, held=True)
                jobs.append((name, point, cfg, duration_s(cfg)))
    out: list[Any] = [None] * len(jobs)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(run_one, cfg, d): j for j, (_, _, cfg, d) in enumerate(jobs)}
        for done, fut in enumerate(as_completed(futs), 1):
            j = futs[fut]
            out[j] = (jobs[j][0], jobs[j][1], fut.result())
            if progress:
                w = 30
                bar = "#" * (w * done // len(jobs))
                sys.stderr.write(f"\r[{bar:<{w}}] {done}/{len(jobs)} "
                                 f"{time.perf_counter() - t0:6.1f} s")
                sys.stderr.flush()
    if progress:
        sys.stderr.write("\n")
    return out


def table(results: list[tuple[str, dict[str, float], dict[str, Any]]]) -> list[dict[str, Any]]:
    """One row per scenario: worst rms (mV), worst overshoot (%), the cycles at the slew
    limit (total and the worst run's share), faults, landings completed."""
    rows = []
    groups = [(name, [m for n, _, m in results if n == name and m["can_lift"]])
              for name in SCENARIOS]
    groups.append(("cannot lift (any)",
                   [m for _, _, m in results if not m["can_lift"] and not m["held"]]))
    groups += [(f"{name}, held at 0 V where it cannot lift",
                [m for n, _, m in results if n == name and m["held"]]) for name in SCENARIOS]
    for name, rs in groups:
        if not rs:
            continue
        rms = [m["rms_v"] for m in rs if m["rms_v"] is not None]
        over = [m["overshoot_pct"] for m in rs if m["overshoot_pct"] is not None]
        rows.append({
            "scenario": name, "runs": len(rs),
            "worst_rms_mv": 1e3 * max(rms) if rms else None,
            "worst_overshoot_pct": max(over) if over else None,
            "slew_cycles": sum(m["slew_cycles"] for m in rs),
            "worst_slew_pct": max(100.0 * m["slew_cycles"] / max(1, m["running_cycles"])
                                  for m in rs),
            "faults": sum(bool(m["fault"]) for m in rs),
            "landed": sum(m["landed"] for m in rs),
        })
    return rows


def failed(m: dict[str, Any]) -> bool:
    """A run that faulted or did not land; where the sphere cannot be lifted, a lift from
    rest that did not end in the capture's fault."""
    if not m["can_lift"] and not m["held"]:
        return not m["fault"].startswith("capture")
    return bool(m["fault"]) or not m["landed"]


def _fmt(v: Any, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table as Markdown."""
    head = ("| scenario | runs | worst rms mV | worst overshoot % | cycles at the slew limit "
            "(worst run) | faults | landings completed |\n|---|---|---|---|---|---|---|")
    body = [f"| {r['scenario']} | {r['runs']} | {_fmt(r['worst_rms_mv'])} | "
            f"{_fmt(r['worst_overshoot_pct'])} | {r['slew_cycles']} "
            f"({r['worst_slew_pct']:.2f} %) | {r['faults']} | {r['landed']} of {r['runs']} |"
            for r in rows]
    return "\n".join([head, *body])


def main(argv: list[str] | None = None) -> int:
    """Entry point; 0 when the box has no fault and every landing completed, 1 otherwise,
    2 on bad input."""
    ap = argparse.ArgumentParser(prog="python -m tools.robustness", description="Run a "
                                 "configuration over the mismatch box in virtual time, in "
                                 "parallel processes, and print the table of "
                                 "docs/robustness.md (exit 1 if any run faulted or did not "
                                 "land).")
    ap.add_argument("--config", help="configuration (default: the built-in defaults)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="overrides of the configuration, e.g. controller.eta=0.1")
    ap.add_argument("--quick", action="store_true", help="16 corners, no draws")
    ap.add_argument("--draws", type=int, default=32, help="random draws inside the box "
                    "besides the corners (default 32; --quick: 0)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the draws and of the noise")
    ap.add_argument("--held", action="store_true", help="also fly the points that cannot "
                    "lift the sphere from its support, started held at 0 V (reported in rows "
                    "of their own)")
    ap.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    ap.add_argument("--json", dest="out", metavar="PATH", help="write every run's metrics "
                    "and the table as JSON")
    ap.add_argument("--out", dest="out", metavar="PATH", help="the same as --json")
    args = ap.parse_args(argv)
    if args.workers < 1 or args.draws < 0:
        print("python -m tools.robustness: --workers must be >= 1, --draws >= 0",
              file=sys.stderr)
        return 2
    try:
        base = load_config(args.config) if args.config else Config()
        if args.set:
            base = with_overrides(base, {k: v[0] for k, v in parse_grid(args.set).items()},
                                  "--set")
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except TuneError as e:
        print(f"python -m tools.robustness: {e}", file=sys.stderr)
        return 2
    points = box_points(base, 0 if args.quick else args.draws, args.seed, args.quick)
    t0 = time.perf_counter()
    results = run_box(base, points, args.workers, args.seed, held=args.held)
    rows = table(results)
    print(f"{len(points)} box points x {len(SCENARIOS)} scenarios, "
          f"{time.perf_counter() - t0:.0f} s")
    print(markdown(rows))
    bad = [(n, p, m) for n, p, m in results if failed(m)]
    for n, p, m in bad[:20]:
        print(f"{n} at {json.dumps({k.rsplit('.', 1)[1]: round(v, 4) for k, v in p.items()})}"
              f": {m['fault'] or 'not landed'}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"table": rows, "runs": [{"scenario": n, "point": p, **m}
                                               for n, p, m in results]}, f, indent=1)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
