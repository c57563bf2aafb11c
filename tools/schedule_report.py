"""The scheduled controller against the paper's fixed model, on the simulated rig.

Usage::

    python -m tools.schedule_report [--report docs/paper/REPORT.md] [--readme README.md]

Each of :data:`MODELS`, with and without the rate constraint, on the staircase and on single
steps (:func:`section` says how), through :func:`maglev_rt.services.tune.run_one`. Prints the
table; ``--report`` / ``--readme`` replace REPORT.md's "Beyond the paper" section and the
table between the README's ``<!-- schedule-table -->`` markers.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

from maglev_rt.config import Config, load_config, with_overrides
from maglev_rt.services.tune import run_one, step_table
from tools import md_table
from tools.paper_scenarios import ENVELOPE_STOP

ROOT = Path(__file__).resolve().parents[1]
STAIRCASE = ROOT / "docs" / "examples" / "staircase.toml"
REPORT = ROOT / "docs" / "paper" / "REPORT.md"
#: Row label -> controller overrides.
MODELS: dict[str, dict[str, Any]] = {
    "paper": {"controller.model": "paper"},
    "derived": {"controller.model": "derived"},
    "scheduled": {"controller.model": "scheduled"},
    "scheduled (gap)": {"controller.model": "scheduled", "controller.schedule_by": "measured"},
}
STEPS_V = (0.9, 1.2, 1.5)
MARK = "<!-- schedule-table -->"


def _run(cfg: Config, model: str, rate: bool, extra: dict[str, Any], duration_s: float
         ) -> dict[str, Any]:
    ov = dict(ENVELOPE_STOP, **extra, **MODELS[model], **{"controller.rate_constraint": rate})
    m = run_one(with_overrides(cfg, ov, f"{model} rate={rate}"), duration_s)
    t, y, r = m["trace"]
    steps = step_table(t, y, r)
    return {"steps": steps, "fault": m["fault"], "end_s": m["end_s"],
            "max_overshoot_pct": max((s["overshoot_pct"] for s in steps), default=None),
            "over_10": sum(s["overshoot_pct"] >= 10.0 for s in steps),
            "settling": [s["settling_s"] for s in steps]}


def results() -> list[dict[str, Any]]:
    """Every (scenario, model, rate constraint) row."""
    stair = load_config(STAIRCASE)
    rows = []
    stair_s = stair.reference.profile[-1].t_s + 1.0
    for rate in (True, False):
        for model in MODELS:
            m = _run(stair, model, rate, {}, stair_s)
            rows.append({"scenario": "staircase", "model": model, "rate": rate, **m})
        for step in STEPS_V:
            for model in MODELS:
                m = _run(Config(), model, rate, {
                    "hal.sim.initial_y_v": 0.0,
                    "reference.profile": [{"t_s": 0.0, "r_v": 0.0}, {"t_s": 0.2, "r_v": step}]},
                    2.0)
                rows.append({"scenario": f"step {step:g} V", "model": model, "rate": rate, **m})
    return rows


def _settle(v: list[float | None], fault: str) -> str:
    if not v:
        return "-"
    if any(s is None for s in v):
        n = sum(s is None for s in v)
        return f"{n} step(s) never" if not fault else "-"
    return f"{max(v):.3f}"  # type: ignore[type-var]


def table(rows: list[dict[str, Any]]) -> list[str]:
    """Markdown table of :func:`results`."""
    return md_table(["scenario", "rate constraint", "model", "held", "max overshoot %",
                     "steps with overshoot >= 10 %", "worst settling s"], (
        [r["scenario"], "with" if r["rate"] else "without", r["model"],
         f"**fell** at {r['end_s']:.2f} s" if r["fault"] else "yes",
         "-" if r["max_overshoot_pct"] is None else f"{r['max_overshoot_pct']:.1f}",
         f"{r['over_10']} of {len(r['steps'])}", _settle(r["settling"], r["fault"])]
        for r in rows))


def reading(report: Path = REPORT) -> str:
    """The hand-written reading of the table (it quotes the figures, so it lives in the
    document, not here): the paragraph after the "Target:" line of ``report``'s section,
    carried over whenever the section is rewritten; check it after a rerun."""
    parts = (report.read_text() if report.exists() else "").partition("\n\nTarget: ")[2]
    return next(iter(parts.split("\n\n")[1:]), "_(reading not written yet)_").strip()


def verdict(rows: list[dict[str, Any]]) -> str:
    """The issue's target, judged: the scheduled model holds every staircase step with
    overshoot < 10 % where the fixed paper model exceeds it or falls."""
    parts = []
    stair = {(r["model"], r["rate"]): r for r in rows if r["scenario"] == "staircase"}
    for rate in (True, False):
        sc, fx = stair["scheduled", rate], stair["paper", rate]
        ok = not sc["fault"] and sc["over_10"] == 0
        fixed_bad = bool(fx["fault"]) or fx["over_10"] > 0
        parts.append(f"{'with' if rate else 'without'} the rate constraint: scheduled "
                     + ("holds every step under 10 %" if ok else
                        ("falls" if sc["fault"] else f"exceeds 10 % on {sc['over_10']} step(s)"))
                     + "; the paper's fixed model "
                     + ("falls" if fx["fault"] else f"exceeds 10 % on {fx['over_10']} step(s)"
                        if fx["over_10"] else "also stays under 10 %")
                     + (" - target met" if ok and fixed_bad else
                        " - target not met" if not ok else
                        " - no difference to show here"))
    return "; ".join(parts) + "."


def section(rows: list[dict[str, Any]], report: Path = REPORT) -> list[str]:
    """The "Beyond the paper" section of REPORT.md (its reading kept from ``report``)."""
    return ["## Beyond the paper: a scheduled model over the whole travel", "",
            "Generated by `python -m tools.schedule_report --report docs/paper/REPORT.md "
            "--readme README.md`. `controller.model = \"scheduled\"`: a bank of models "
            "derived every 0.25 V over [-2, 2] V, the one nearest the reference predicting, "
            "switched bumplessly (integral state, plan and warm start carried over); against "
            "the paper's eq. (18) (`paper`, fixed at y = 0) and the model derived at y = 0 "
            "(`derived`); \"scheduled (gap)\" picks the model by the measured gap instead "
            "(`controller.schedule_by = \"measured\"`, the other reading). Simulated rig, "
            "true state fed back (as sections 5.1-5.3), the run stops when the sphere leaves "
            "[-2, 2] V. Staircase: from rest at -1.5 V, 0.5 V "
            "steps every 1 s up to +1.5 V and back (12 steps, `docs/examples/staircase.toml`); "
            "single steps from rest at 0 V at t = 0.2 s. Overshoot in % of the step, settling "
            "into 2 % of the step.", "", *table(rows), "", f"Target: {verdict(rows)}", "",
            reading(report), ""]


def _replace_readme(path: Path, rows: list[dict[str, Any]]) -> None:
    text = path.read_text()
    block = f"{MARK}\n" + "\n".join(table(rows)) + f"\n\n{verdict(rows)}\n{MARK}"
    if text.count(MARK) != 2:
        raise SystemExit(f"{path}: needs two {MARK} lines around the table")
    path.write_text(re.sub(f"{MARK}.*?{MARK}", lambda _: block, text, flags=re.S))


def _replace_report(path: Path, rows: list[dict[str, Any]]) -> None:
    head = path.read_text().split("## Beyond the paper")[0].rstrip("\n")
    path.write_text(head + "\n\n" + "\n".join(section(rows, path)))


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = argparse.ArgumentParser(prog="python -m tools.schedule_report",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--report", type=Path, help="REPORT.md whose 'Beyond the paper' section "
                    "to replace")
    ap.add_argument("--readme", type=Path, help="README.md whose table to replace")
    args = ap.parse_args(argv)
    rows = results()
    print("\n".join(table(rows)))
    print(verdict(rows))
    if args.report:
        _replace_report(args.report, rows)
    if args.readme:
        _replace_readme(args.readme, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
