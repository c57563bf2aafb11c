"""Reproduce the paper's section 5 in closed loop: figures, metrics.json and REPORT.md.

Usage::

    python -m tools.reproduce_paper --out DIR [--config PATH] [--seeds 20] [--no-choices]
                                   [--format png|svg|pdf]

Every scenario runs through the daemon (the same loop, supervisor and actuator limits)
in virtual time against the simulated nonlinear rig. ``DIR`` receives ``fig3a.png``,
``fig3b.png``, ``fig4a.png``, ``fig4b.png``, ``fig5.png``, ``fig6.png`` (the paper's figures
redrawn), ``metrics.json`` and ``REPORT.md`` (each claim, our numbers, holds or not, and
what the modelling choices change).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from maglev_rt.config import Config, load_config
from maglev_rt.control.plant import prediction_model
from tools import md_table
from tools.bench import Progress
from tools.paper_scenarios import Scenario, Trace, paper_scenarios, run_scenario
from tools.plot_recording import FORMATS, pyplot
from tools.schedule_report import results as schedule_results
from tools.schedule_report import section as schedule_section

#: The modelling choices whose effect REPORT.md shows (issue 2, item 6).
CHOICE_GRID = [
    {"hal.sim.actuator": a, "controller.u_prev_source": u}
    for a in ("continuous-slew", "per-sample-limiter") for u in ("applied", "command")
]
CHOICE_SCENARIOS = ("5.1-N5-M5", "5.1-N6-M5", "5.2-0.85-with", "5.2-0.85-without",
                    "5.2-0.9-with", "5.2-0.9-without", "5.3-etanone", "5.3-eta0.2")


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def evaluate_claims(m: dict[str, dict[str, Any]], tr: dict[str, Trace]) -> list[dict[str, Any]]:
    """Each of the paper's claims: what it says, our numbers, whether it holds."""
    claims: list[dict[str, Any]] = []

    def add(section: str, claim: str, numbers: str, holds: bool, note: str = "") -> None:
        claims.append({"section": section, "claim": claim, "numbers": numbers,
                       "holds": bool(holds), "note": note})

    n5 = m["5.1-N5-M5"]
    add("5.1", "N = 5 is unstable",
        f"diverged: {_fmt(n5['diverged'])} at {_fmt(n5['diverged_at_s'])} s", n5["diverged"])
    os_n = [m[f"5.1-N{n}-M5"]["overshoot_pct"] for n in (6, 10, 20, 50)]
    add("5.1", "less damping for smaller N (N = 6, 10, 20, 50)",
        "overshoot % " + ", ".join(_fmt(v, 3) for v in os_n),
        all(v is not None for v in os_n) and all(a > b for a, b in pairwise(os_n)))
    y4, y5 = tr["5.1-N20-M4"].y_v, tr["5.1-N20-M5"].y_v
    n = min(y4.size, y5.size)
    d45 = float(np.max(np.abs(y4[:n] - y5[:n])))
    add("5.1", "M = 4 and M = 5 are indistinguishable (N = 20)",
        f"max |y_M4 - y_M5| = {d45 * 1e3:.2f} mV ({100 * d45 / 0.2:.2f} % of the step)",
        d45 < 0.02 * 0.2, "criterion fixed beforehand: < 2 % of the step (the settling band)")
    os_m = [m[f"5.1-N20-M{k}"]["overshoot_pct"] for k in (1, 2, 4, 5)]
    st_m = [m[f"5.1-N20-M{k}"]["settling_s"] for k in (1, 2, 4, 5)]
    add("5.1", "M above 4 brings no improvement",
        "overshoot % (M=1,2,4,5) " + ", ".join(_fmt(v, 3) for v in os_m)
        + "; settling s " + ", ".join(_fmt(v, 3) for v in st_m),
        st_m[2] is not None and st_m[3] is not None and abs(st_m[2] - st_m[3]) <= 0.01)
    w85, wo85 = m["5.2-0.85-with"], m["5.2-0.85-without"]
    add("5.2", "without the rate constraint the controller asks for moves the driver cannot "
        "make (0.85 V)",
        f"first move {_fmt(wo85['first_du_v'])} V, largest {_fmt(wo85['max_abs_du_v'])} V "
        "(driver: 0.25 V per 5 ms)", abs(wo85["first_du_v"]) > 0.25)
    worse = (not wo85["diverged"] and wo85["overshoot_pct"] is not None
             and w85["overshoot_pct"] is not None
             and wo85["overshoot_pct"] >= 3 * max(w85["overshoot_pct"], 1.0))
    add("5.2", "... and the response is poor; with the rate constraint it is good (0.85 V)",
        f"overshoot without {_fmt(wo85['overshoot_pct'], 3)} % vs with "
        f"{_fmt(w85['overshoot_pct'], 3)} %; settling {_fmt(wo85['settling_s'], 3)} s vs "
        f"{_fmt(w85['settling_s'], 3)} s", worse,
        "criterion: not diverged, overshoot at least 3x the constrained one" if worse
        else "the unconstrained run diverged or was not clearly worse")
    wo90, w90 = m["5.2-0.9-without"], m["5.2-0.9-with"]
    add("5.2", "at 0.9 V without the rate constraint the sphere falls",
        f"diverged: {_fmt(wo90['diverged'])} at {_fmt(wo90['diverged_at_s'])} s",
        wo90["diverged"])
    add("5.2", "with the rate constraint in the QP: never more than 0.25 V per sample, "
        "0.85 and 0.9 V both fine",
        f"largest move {_fmt(max(w85['max_abs_du_v'], w90['max_abs_du_v']))} V; diverged "
        f"{_fmt(w85['diverged'])}/{_fmt(w90['diverged'])}",
        max(w85["max_abs_du_v"], w90["max_abs_du_v"]) <= 0.25 + 1e-9
        and not w85["diverged"] and not w90["diverged"])
    e0 = m["5.3-etanone"]
    add("5.3", "K 10 % low, no integral action: negative steady-state error",
        f"ss error {_fmt(e0['ss_error_v'])} V", (e0["ss_error_v"] or 0.0) < -0.02 * 0.2)
    ss_i = [m[f"5.3-eta{e}"]["ss_error_v"] for e in ("0.05", "0.1", "0.2")]
    add("5.3", "integral action removes it (eta = 0.05, 0.1, 0.2)",
        "ss error V " + ", ".join(_fmt(v) for v in ss_i),
        all(v is not None and abs(v) < 0.02 * 0.2 for v in ss_i),
        "criterion: |mean error over the last 0.2 s| < 2 % of the step")
    st_i = [m[f"5.3-eta{e}"]["settling_s"] for e in ("0.05", "0.1", "0.2")]
    mono = all(v is not None for v in st_i) and all(a > b for a, b in pairwise(st_i))
    late = [float(np.mean(np.abs(t.r_v - t.y_v)[t.t_s >= 0.3]))
            for t in (tr[f"5.3-eta{e}"] for e in ("0.05", "0.1", "0.2"))]
    add("5.3", "the correction is faster for larger eta",
        "settling s (eta = 0.05, 0.1, 0.2) " + ", ".join(_fmt(v, 3) for v in st_i)
        + "; mean |e| after 0.3 s " + ", ".join(f"{v * 1e3:.3g} mV" for v in late), mono,
        "" if mono else "by settling time it holds from 0.05 to 0.1 only; by the mean error "
        "after 0.3 s (a measure chosen after seeing that) it holds for all three")
    clean = m["5.1-N20-M4"]["rms_error_v"]
    r1, r10, r100 = (m[f"5.4-rho{r}"]["rms_error_v"] for r in (1, 10, 100))
    add("5.4", "sensor noise (0.01 V) with the numerical derivative degrades tracking",
        f"rms error 0.5 s..end: {_fmt(r1)} V vs {_fmt(clean)} V noise-free",
        r1 is not None and clean is not None and r1 > 3 * clean)
    meas = [m[f"5.4-rho{r}"]["rms_error_measured_v"] for r in (1, 10, 100)]
    add("5.4", "a larger rho partly compensates",
        f"rms error of the true output, rho = 1, 10, 100: {_fmt(r1)}, {_fmt(r10)}, "
        f"{_fmt(r100)} V (of the noisy reading: " + ", ".join(_fmt(v) for v in meas) + " V)",
        r10 is not None and r100 is not None and r1 is not None and r10 < r1 and r100 < r1,
        "criterion: rho = 10 and rho = 100 both below rho = 1")
    return claims


def _plots(out: Path, tr: dict[str, Trace], fmt: str = "png") -> None:
    plt = pyplot()

    def save(f: Any, ax: Any, name: str, title: str, ylabel: str) -> None:
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        f.tight_layout()
        f.savefig(out / f"{name}.{fmt}")
        plt.close(f)

    def fig(name: str, title: str, series: list[tuple[str, str, str]]) -> None:
        f, ax = plt.subplots(figsize=(7, 4), dpi=110)
        for sid, label, style in series:
            t = tr[sid]
            mark = f" (diverged at {t.diverged_at_s:.2f} s)" if t.diverged_at_s is not None else ""
            ax.plot(t.t_s, t.y_v, style, label=label + mark, lw=1.4)
        first = tr[series[0][0]]
        ax.step(first.t_s, first.r_v, "k:", where="post", lw=1, label="reference")
        save(f, ax, name, title, "y (V)")

    fig("fig3a", "Fig. 3a: +0.2 V step, rho = 1, M = 5, varying N",
        [(f"5.1-N{n}-M5", f"N = {n}", "-") for n in (6, 10, 20, 50)])
    fig("fig3b", "Fig. 3b: +0.2 V step, N = 20, varying M",
        [("5.1-N20-M1", "M = 1", "-"), ("5.1-N20-M2", "M = 2", "-"),
         ("5.1-N20-M4", "M = 4", "-"), ("5.1-N20-M5", "M = 5", "--")])
    # 4a: the unconstrained controller's command against what the driver can implement
    f, ax = plt.subplots(figsize=(7, 4), dpi=110)
    t = tr["5.2-0.85-without"]
    ax.step(t.t_s, t.u_cmd_v, "-", where="post", label="MPC output, no rate constraint in the QP")
    ax.step(t.t_s, t.u_v, "--", where="post", label="implementable (50 V/s, [-3, 5] V)")
    ax.set_xlim(0, 0.5)
    save(f, ax, "fig4a", "Fig. 4a: +0.85 V step, control signal", "u (V)")
    fig("fig4b", "Fig. 4b: +0.85 V step, with and without the rate constraint",
        [("5.2-0.85-without", "no rate constraint in the QP", "--"),
         ("5.2-0.85-with", "rate constraint in the QP", "-"),
         ("5.2-0.9-without", "0.9 V, no rate constraint", ":")])
    fig("fig5", "Fig. 5: +0.2 V step, K 10 % below nominal",
        [("5.3-etanone", "no integral action", "-"), ("5.3-eta0.05", "eta = 0.05", "-"),
         ("5.3-eta0.1", "eta = 0.1", "-"), ("5.3-eta0.2", "eta = 0.2", "-")])
    fig("fig6", "Fig. 6: noise 0.01 V, speed by numerical derivative (true output, seed 0)",
        [("5.1-N20-M4", "no noise, rho = 1", "k-"), ("5.4-rho1", "rho = 1", "-"),
         ("5.4-rho10", "rho = 10", "-"), ("5.4-rho100", "rho = 100", "-"),
         ("5.4-kalman-rho1", "Kalman filter, rho = 1", "--")])


def _report(out: Path, cfg: Config, claims: list[dict[str, Any]],
            scen: list[tuple[Scenario, dict[str, Any]]], choices: list[dict[str, Any]],
            model_info: dict[str, Any], seconds: float) -> None:
    lines = ["# The paper's section 5, reproduced", "",
             "Generated by `python -m tools.reproduce_paper` "
             f"({seconds:.0f} s). Every run goes through the daemon's own loop in virtual time "
             "against the simulated nonlinear rig (RK4, 0.5 ms sub-steps).", "",
             "## Choices", "",
             f"- Prediction model: `{model_info['model_choice']}` (eq. 18 as printed). Its `Bd` "
             "is that of m = 0.0210 kg; the simulated plant has the printed m = 0.0212 kg "
             "(0.48 % input-gain mismatch; see `maglev_rt/control/plant.py`).",
             f"- Actuator: `{cfg.hal.sim.actuator}` (the driver's output ramps at 50 V/s within "
             "the sample, after saturation to [-3, 5] V); the daemon's own limiter also "
             "limits every written value to 0.25 V per sample.",
             f"- The controller's u[k-1]: `{cfg.controller.u_prev_source}` (the value written "
             "after the limits).",
             "- Speed: sections 5.1-5.3 feed the controller the simulated plant's true "
             "[y, dy/dt] (`estimator.kind = \"oracle\"`), as the paper does before 5.4; 5.4 "
             "uses the numerical derivative of the noisy reading.",
             "- Reference held constant over the horizon (no preview); soft output "
             "constraints [-2, 2] V; a run stops when y leaves [-2, 2] V.", "",
             "## Claims", "", *md_table(["§", "claim", "ours", "holds"], (
                 [c["section"], c["claim"].replace("|", "\\|"),  # a literal | (|e|) in a cell
                  (c["numbers"] + (f" ({c['note']})" if c["note"] else "")).replace("|", "\\|"),
                  "yes" if c["holds"] else "**no**"] for c in claims)),
             "", "## Scenarios", "", *md_table(
                 ["id", "diverged", "overshoot %", "settling s", "rise s", "ss error V",
                  "first du V", "max abs du V", "rms error V"],
                 ([sc.id, _fmt(mm["diverged"]) + (f" ({_fmt(mm['diverged_at_s'], 3)} s)"
                                                  if mm["diverged"] else ""),
                   *(_fmt(mm[k], 3) for k in ("overshoot_pct", "settling_s", "rise_s",
                                              "ss_error_v", "first_du_v", "max_abs_du_v",
                                              "rms_error_v"))] for sc, mm in scen)),
             "", "## What the modelling choices change", "",
             "Each cell: overshoot %, or the time the sphere left [-2, 2] V.", "", *md_table(
                 ["actuator", "u[k-1]", "model", *CHOICE_SCENARIOS],
                 ([row["actuator"], row["u_prev_source"], row["model"],
                   *(f"fell {mm['diverged_at_s']:.2f} s" if mm["diverged"]
                     else f"{mm['overshoot_pct']:.0f} %"
                     for mm in (row["metrics"][sid] for sid in CHOICE_SCENARIOS))]
                  for row in choices))]
    lines += ["", "## Notes", "",
              "- Section 5.2 depends on the actuator model and on which u[k-1] the controller "
              "sees (table above): with the continuous 50 V/s slew the paper's picture "
              "appears (0.85 V poor, 0.9 V falls without the rate constraint in the QP); with "
              "a per-sample limiter and the applied input fed back the unconstrained controller "
              "survives 0.9 V; when the controller believes its own unlimited command, even "
              "0.85 V falls. The rate constraint in the QP makes every variant fine.",
              "- Section 5.3: the runs start at the nominal u_bar, which is not an equilibrium "
              "of the 10 %-weaker plant, so the sphere first drops; the overshoot figures "
              "include that drop. A larger eta removes the offset faster at first; eta = 0.2 "
              "overshoots more and its last entry into the 2 % band is not earlier than "
              "eta = 0.1's.",
              "- Section 5.4 judges the plant's true output y (the noisy reading's rms error, "
              "which contains the 0.01 V noise itself, is given beside it; both readings "
              "order the three rho the same way).",
              "- Section 5.4 is a mean over "
              f"{scen[-1][0].seeds} noise seeds; the Kalman filter (not in the paper) is "
              "shown for comparison.", ""]
    lines += schedule_section(schedule_results())
    (out / "REPORT.md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog="python -m tools.reproduce_paper",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--config", help="base configuration (default: the built-in defaults)")
    ap.add_argument("--seeds", type=int, default=20, help="noise seeds for 5.4 (default 20)")
    ap.add_argument("--no-choices", action="store_true",
                    help="skip the modelling-choice comparison")
    ap.add_argument("--format", choices=FORMATS, default="png",
                    help="figure format (default png; svg or pdf for a paper)")
    args = ap.parse_args(argv)
    base = load_config(args.config) if args.config else Config()
    args.out.mkdir(parents=True, exist_ok=True)
    scenarios = paper_scenarios(seeds_54=args.seeds)
    byid = {s.id: s for s in scenarios}
    grid = [] if args.no_choices else [dict(g, **{"controller.model": mdl})
                                       for g in CHOICE_GRID for mdl in ("paper", "derived")]
    prog = Progress(total=len(scenarios) + len(grid) * len(CHOICE_SCENARIOS))
    t0 = time.perf_counter()
    metrics: dict[str, dict[str, Any]] = {}
    traces: dict[str, Trace] = {}
    for sc in scenarios:
        metrics[sc.id], traces[sc.id] = run_scenario(sc, base)
        prog(sc.id)
    choices = []
    for g in grid:
        row: dict[str, Any] = {"actuator": g["hal.sim.actuator"],
                               "u_prev_source": g["controller.u_prev_source"],
                               "model": g["controller.model"], "metrics": {}}
        for sid in CHOICE_SCENARIOS:
            row["metrics"][sid], _ = run_scenario(byid[sid], base, g)
            prog(f"choices {sid}")
        choices.append(row)
    model = prediction_model(base.rig.plant_params(), base.controller.y_bar_v,
                             base.loop.period_s, base.controller.model)
    model_info = {"Ad": model.ad.tolist(), "Bd": model.bd.tolist(), "u_bar_v": model.u_bar_v,
                  "model_choice": model.choice}
    claims = evaluate_claims(metrics, traces)
    doc = {"model": model_info, "actuator": base.hal.sim.actuator,
           "u_prev_source": base.controller.u_prev_source,
           "scenarios": [{"id": s.id, "section": s.section, "params": s.params(),
                          **metrics[s.id]} for s in scenarios],
           "claims": claims, "choices": choices}
    (args.out / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n")
    _plots(args.out, traces, args.format)
    _report(args.out, base, claims, [(s, metrics[s.id]) for s in scenarios], choices,
            model_info, time.perf_counter() - t0)
    held = sum(c["holds"] for c in claims)
    print(f"{held}/{len(claims)} claims hold; wrote {args.out}/REPORT.md, metrics.json and "
          f"6 figures ({args.format})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
