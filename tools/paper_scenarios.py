"""The paper's section-5 scenarios, run in closed loop through the daemon in virtual time.

Each scenario is a set of config overrides on the default configuration; it runs through
:func:`maglev_rt.runtime.session.build_session` (the same loop, supervisor and limits as the
daemon) against the simulated rig, and its metrics are computed from the loop's own
per-cycle statistics. Definitions (issue 2): ``e = r - y``; overshoot ``100 (max y - r) /
step`` floored at 0; settling = first time after which ``|e|`` stays within 2 % of the
step; rise = 10 % to 90 %; ``ss_error_v`` = mean ``e`` over the last 0.2 s; ``rms_error_v``
= rms ``e`` from 0.5 s to the end; diverged = ``y`` leaves [-2, 2] V (or the gap reaches
0) and the run stops there. ``y`` is the plant's true output; with sensor noise (section
5.4) the rms error of the noisy reading, which includes the noise itself, is reported
beside it as ``rms_error_measured_v`` (the other reading of "y").
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.session import build_session
from maglev_rt.services.tune import TrueOutputTap

#: The paper's settings where the rig defaults differ (docs/robustness.md): its tuning
#: (rho = 1), the reference's steps as steps, the Kalman filter of its 5.4 comparison without
#: a disturbance state, the setpoint margin of its 0.9 V step. docs/paper is run with these.
PAPER_PROFILE: dict[str, Any] = {
    "controller.rho": 1.0, "reference.rate_limit_v_per_s": 0.0, "reference.max_jump_v": 0.5,
    "estimator.disturbance": False, "estimator.process_std_v_per_s2": 50.0,
    "estimator.disturbance_std_v": 0.001, "safety.setpoint_margin_v": 0.1}
#: The run stops the moment the sphere leaves [-2, 2] V; the true state fed back, no telemetry
#: (also :mod:`tools.schedule_report`'s); the paper's profile.
ENVELOPE_STOP: dict[str, Any] = PAPER_PROFILE | {
    "safety.y_min_v": -2.0, "safety.y_max_v": 2.0, "safety.envelope_samples": 1,
    "safety.landing_timeout_s": 0.01, "estimator.kind": "oracle", "telemetry.enabled": False}
#: Settings shared by every scenario: a single step at t = 0 from rest at 0, the paper's
#: limits, and its integrator, eq. (14) on every solve: no anti-windup (README "Anti-windup").
BASE_OVERRIDES: dict[str, Any] = ENVELOPE_STOP | {"hal.sim.initial_y_v": 0.0,
                                                  "controller.anti_windup": False}


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run (or a mean over ``seeds`` runs) of section 5."""

    id: str
    section: str
    n: int = 20
    m: int = 4
    rho: float = 1.0
    eta: float | None = None
    step_v: float = 0.2
    rate_constraint: bool = True
    k_scale: float = 1.0
    noise_std_v: float = 0.0
    estimator: str = "oracle"
    seeds: int = 1
    duration_s: float = 1.5

    def params(self) -> dict[str, Any]:
        """The ``params`` object of metrics.json (every field but ``id`` and ``section``)."""
        d = asdict(self)
        return {"N": self.n, "M": self.m} | {k: d[k] for k in list(d)[4:]}


def paper_scenarios(seeds_54: int = 20) -> list[Scenario]:
    """Every scenario of section 5, with the ids of issue 2."""
    out = [Scenario(f"5.1-N{n}-M5", "5.1", n=n, m=5) for n in (5, 6, 10, 20, 50)]
    out += [Scenario(f"5.1-N20-M{m}", "5.1", m=m) for m in (1, 2, 4, 5)]
    out += [Scenario(f"5.2-{s}-{w}", "5.2", step_v=float(s), rate_constraint=w == "with")
            for s in ("0.85", "0.9") for w in ("with", "without")]
    out += [Scenario(f"5.3-eta{e}", "5.3", eta=None if e == "none" else float(e), k_scale=0.9,
                     duration_s=2.0) for e in ("none", "0.05", "0.1", "0.2")]
    out += [Scenario(f"5.4-rho{r}", "5.4", rho=float(r), noise_std_v=0.01,
                     estimator="derivative", seeds=seeds_54) for r in (1, 10, 100)]
    out.append(Scenario("5.4-kalman-rho1", "5.4", noise_std_v=0.01, estimator="kalman",
                        seeds=seeds_54))
    return out


@dataclass
class Trace:
    """One run's time series (up to the end of the scenario or the divergence)."""

    t_s: NDArray[np.float64]
    y_v: NDArray[np.float64]
    r_v: NDArray[np.float64]
    u_cmd_v: NDArray[np.float64]
    u_v: NDArray[np.float64]
    du_cmd_v: NDArray[np.float64]
    diverged_at_s: float | None
    y_meas_v: NDArray[np.float64]


def scenario_config(sc: Scenario, base: Config, seed: int = 0,
                    choices: dict[str, Any] | None = None) -> Config:
    """The configuration of one run of ``sc`` (``choices``: actuator, u_prev, model...)."""
    ov = BASE_OVERRIDES | {
        "controller.prediction_horizon": sc.n,
        "controller.control_horizon": sc.m,
        "controller.rho": sc.rho,
        "controller.eta": 0.0 if sc.eta is None else sc.eta,
        "controller.rate_constraint": sc.rate_constraint,
        "hal.sim.k_scale": sc.k_scale,
        "hal.sim.noise_std_v": sc.noise_std_v,
        "hal.sim.seed": seed,
        "estimator.kind": sc.estimator,
        "reference.profile": [{"t_s": 0.0, "r_v": sc.step_v}],
    } | ({"estimator.measurement_std_v": max(sc.noise_std_v, 1e-4)}
         if sc.estimator == "kalman" else {})
    return with_overrides(base, ov | (choices or {}), f"scenario {sc.id}")


def run_once(cfg: Config, duration_s: float) -> Trace:
    """Run one configuration in virtual time; the trace up to ``duration_s`` or divergence.

    ``Trace.y_v`` is the plant's true output (what the metrics judge), ``y_meas_v`` the
    sensor reading the controller saw (they differ only with sensor noise).
    """
    session = build_session(cfg, "virtual", duration_s)
    tap = TrueOutputTap(session.device, session.stats.capacity)
    session.loop.device = tap  # one read per cycle: row k of the stats is read k
    session.run()
    st = session.stats
    t = st.retained("t_s")
    y_meas = st.retained("y_v")
    y = tap.y_true_v[:t.size]
    keep = t < duration_s - 1e-9
    out = np.flatnonzero(keep & ~((y >= -2.0) & (y <= 2.0)))
    diverged_at = float(t[out[0]]) if out.size else None
    if out.size:
        keep &= np.arange(t.size) <= out[0]
    sel = {k: st.retained(k)[keep] for k in ("u_cmd_v", "u_v", "du_cmd_v", "r_v")}
    return Trace(t[keep], y[keep], sel["r_v"], sel["u_cmd_v"], sel["u_v"], sel["du_cmd_v"],
                 diverged_at, y_meas[keep])


def trace_metrics(tr: Trace, step_v: float) -> dict[str, Any]:
    """The per-run metrics of metrics.json."""
    e = tr.r_v - tr.y_v
    diverged = tr.diverged_at_s is not None
    m: dict[str, Any] = {"diverged": diverged, "diverged_at_s": tr.diverged_at_s,
                         "first_du_v": float(tr.du_cmd_v[0]),
                         "max_abs_du_v": float(np.max(np.abs(tr.du_cmd_v)))}
    if diverged:
        m.update(overshoot_pct=None, settling_s=None, rise_s=None, ss_error_v=None,
                 rms_error_v=None, rms_error_measured_v=None)
        return m
    m["overshoot_pct"] = max(0.0, 100.0 * (float(tr.y_v.max()) - step_v) / step_v)
    outside = np.flatnonzero(np.abs(e) > 0.02 * abs(step_v))
    m["settling_s"] = (0.0 if outside.size == 0 else float(tr.t_s[outside[-1] + 1])
                       if outside[-1] + 1 < tr.t_s.size else None)
    frac = tr.y_v / step_v
    i10 = np.flatnonzero(frac >= 0.1)
    i90 = np.flatnonzero(frac >= 0.9)
    m["rise_s"] = float(tr.t_s[i90[0]] - tr.t_s[i10[0]]) if i10.size and i90.size else None
    last = tr.t_s >= tr.t_s[-1] - 0.2 + 1e-9
    m["ss_error_v"] = float(np.mean(e[last]))
    tail = tr.t_s >= 0.5
    m["rms_error_v"] = float(np.sqrt(np.mean(e[tail] ** 2)))
    # the other reading of "y": the noisy sensor reading (includes the noise itself)
    e_meas = (tr.r_v - tr.y_meas_v)[tail]
    m["rms_error_measured_v"] = float(np.sqrt(np.mean(e_meas ** 2)))
    return m


def mean_metrics(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds (``diverged`` if any run diverged; means over the others)."""
    out: dict[str, Any] = {"diverged": any(r["diverged"] for r in runs)}
    times = [r["diverged_at_s"] for r in runs if r["diverged_at_s"] is not None]
    out["diverged_at_s"] = min(times) if times else None
    for k in ("overshoot_pct", "settling_s", "rise_s", "ss_error_v", "first_du_v",
              "max_abs_du_v", "rms_error_v", "rms_error_measured_v"):
        vals = [r[k] for r in runs if r[k] is not None]
        out[k] = float(np.mean(vals)) if vals and len(vals) == len(runs) else None
    out["diverged_runs"] = sum(r["diverged"] for r in runs)
    return out


def run_scenario(sc: Scenario, base: Config, choices: dict[str, Any] | None = None
                 ) -> tuple[dict[str, Any], Trace]:
    """Run every seed of ``sc``; metrics (means over seeds) and the first seed's trace."""
    trs = [run_once(scenario_config(sc, base, seed, choices), sc.duration_s)
           for seed in range(sc.seeds)]
    runs = [trace_metrics(tr, sc.step_v) for tr in trs]
    return (runs[0] if sc.seeds == 1 else mean_metrics(runs)), trs[0]
