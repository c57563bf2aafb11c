"""Faults the rig does not report, rehearsed from the configuration ([hal.sim] fault = ...),
in virtual time: the plausibility tests (stuck sensor, implausible reading), the sample
age, the start wait, and every configured fault kind ending safe with its reason."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.control.plant import prediction_model
from maglev_rt.runtime.plausibility import PlausibilityMonitor
from maglev_rt.runtime.session import (
    EXIT_DEVICE,
    EXIT_FAULT,
    EXIT_OK,
    Session,
    build_session,
    summarise,
)
from maglev_rt.runtime.supervisor import RAMP_DOWN, SAFE

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "maglev_rt.cli"]


def run(over: dict, duration_s: float = 9.0) -> Session:
    s = build_session(with_overrides(Config(), over), "virtual", duration_s)
    s.run()
    return s


def fault_time_s(s: Session) -> float:
    return next(e.t_s for e in s.supervisor.events if e.kind == "fault")


def safe_time_s(s: Session) -> float:
    return next(e.t_s for e in s.supervisor.events if e.state_to == "safe")


# ------------------------------------------------------------ no false alarms


@pytest.mark.parametrize("over", [
    {},
    {"hal.sim.k_scale": 0.9},
    *({"hal.sim.noise_std_v": 0.01, "hal.sim.seed": seed} for seed in range(4)),
    {"hal.sim.noise_std_v": 0.01, "hal.sim.k_scale": 0.9, "hal.sim.seed": 5},
    {"hal.sim.noise_std_v": 0.01, "estimator.kind": "kalman", "hal.sim.seed": 6},
    *({"hal.sim.noise_std_v": 0.02, "hal.sim.seed": seed} for seed in range(4)),
    {"hal.sim.noise_std_v": 0.02, "hal.sim.k_scale": 0.9, "hal.sim.seed": 7},
    *({"hal.sim.noise_std_v": n, "hal.sim.initial_y_v": 2.5, "hal.sim.seed": 9}
      for n in (0.0, 0.01, 0.02)),
], ids=["default", "k0.9", "noise-s0", "noise-s1", "noise-s2", "noise-s3", "noise-k0.9",
        "noise-kalman", "noise0.02-s0", "noise0.02-s1", "noise0.02-s2", "noise0.02-s3",
        "noise0.02-k0.9", "capture", "capture-noise", "capture-noise0.02"])
def test_plausibility_defaults_never_fire_on_the_default_profile(over: dict) -> None:
    """No false fault over the default profile and its landing (the run's end), also with
    twice the paper's noise, and from rest on the support (capture, hand-over, landing)."""
    s = run(over, 12.0 if "hal.sim.initial_y_v" in over else 9.0)
    assert [e.state_to for e in s.supervisor.events][-3:] == ["landing", "ramp_down", "safe"]
    assert s.exit_code == EXIT_OK and s.supervisor.fault_reason == "", s.supervisor.fault_reason


# ------------------------------------------------------------ stuck sensor


def test_stuck_sensor_faults_with_its_reason() -> None:
    """The done-when case: [hal.sim] fault = "stuck", fault_after_s = 2, default config
    (noise-free). The reading freezes where the loop already holds the sphere; the fault
    comes when the coil next moves (the 4 s reference step)."""
    s = run({"hal.sim.fault": "stuck", "hal.sim.fault_after_s": 2.0})
    assert s.exit_code == EXIT_FAULT
    assert s.supervisor.fault_reason.startswith("stuck sensor: "), s.supervisor.fault_reason
    assert 4.0 <= fault_time_s(s) <= 4.1  # documented in docs/faults.md
    assert s.supervisor.state == SAFE and safe_time_s(s) - fault_time_s(s) < 0.2
    assert "landing" not in [e.state_to for e in s.supervisor.events]  # ramp at once


def test_stuck_noisy_sensor_faults_within_stuck_samples() -> None:
    s = run({"hal.sim.fault": "stuck", "hal.sim.fault_after_s": 2.0,
             "hal.sim.noise_std_v": 0.01})
    assert s.supervisor.fault_reason.startswith("stuck sensor: ")
    assert "the sensor was live before" in s.supervisor.fault_reason
    assert 2.0 < fault_time_s(s) <= 2.0 + 21 * 0.005 + 1e-9


def run_with_truth(over: dict, duration_s: float = 4.0) -> tuple[Session, list[tuple[float, float]]]:
    """:func:`run`, recording the simulated rig's true gap at every read: (t_s, y_true_v)."""
    s = build_session(with_overrides(Config(), over), "virtual", duration_s, open_device=False)
    dev, truth = s.device, []
    read = dev.read

    def read_and_record(out: object) -> None:
        read(out)
        truth.append((dev.t_s, dev.y_true_v))

    dev.read = read_and_record
    s.run()
    return s, truth


@pytest.mark.parametrize("noise_v", [0.0, 0.01, 0.02])
def test_sensor_stuck_at_another_value_faults_before_the_sphere_leaves_the_envelope(
        noise_v: float) -> None:
    """The issue's case: the reading jumps from 0.2 V to 0.5 V and stays there. Undetected,
    the misled loop throws the sphere out of the envelope toward the magnet 80 ms later
    and onto it at 100 ms (measured with the tests off). The jump test faults at the
    jump's sample, the coil ramps down and the true gap never leaves toward the magnet."""
    fault = {"hal.sim.fault": "stuck", "hal.sim.fault_after_s": 2.0,
             "hal.sim.fault_value_v": 0.5, "hal.sim.noise_std_v": noise_v, "hal.sim.seed": 3}
    s, truth = run_with_truth(fault)
    why = s.supervisor.fault_reason
    assert why.startswith("implausible reading: y=0.5000 V jumped +"), why
    assert fault_time_s(s) <= 2.0 + 1e-9  # the jump's own sample
    assert min(y for t, y in truth if t >= 2.0) > -0.5 and not s.device.touched_magnet
    # the yardstick: without the tests the same fault puts the sphere on the magnet
    s, truth = run_with_truth(fault | {"safety.implausible_jump_v": 10.0,
                                       "safety.implausible_innovation_v": 10.0,
                                       "safety.stuck_motion_v": 100.0})
    left = next(t for t, y in truth if t >= 2.0 and y < -2.0)
    assert 2.05 <= left <= 2.08 and s.device.touched_magnet, left


def test_sensor_stuck_at_another_value_without_the_jump_test_is_a_stuck_sensor() -> None:
    """With the jump test off the stuck test sees it: the coil pushes and the reading does
    not move (from the third equal reading on, not only after stuck_samples)."""
    s = run({"hal.sim.fault": "stuck", "hal.sim.fault_after_s": 2.0,
             "hal.sim.fault_value_v": 0.5, "safety.implausible_jump_v": 1.0})
    assert s.supervisor.fault_reason.startswith("stuck sensor: y=0.5000 V")
    assert "the applied input should have moved it" in s.supervisor.fault_reason
    assert fault_time_s(s) < 2.0 + 10 * 0.005


def test_stuck_samples_and_motion_are_configurable() -> None:
    s = run({"hal.sim.fault": "stuck", "hal.sim.fault_after_s": 2.0,
             "hal.sim.noise_std_v": 0.01, "safety.stuck_samples": 60,
             "safety.stuck_motion_v": 100.0})  # the live test alone
    assert s.supervisor.fault_reason.startswith("stuck sensor: ")
    assert 2.0 + 55 * 0.005 < fault_time_s(s) <= 2.0 + 61 * 0.005 + 1e-9


# ------------------------------------------------------------ implausible reading


def test_implausible_reading_faults_with_its_reason() -> None:
    """A noisy reading the coil cannot explain (it follows a 0.2 V, 20 Hz signal, or jumps
    by 0.5 V, while the input holds): the innovation's mean magnitude exceeds the limit;
    the same noise alone does not."""
    cfg = Config()
    model = prediction_model(cfg.rig.plant_params(), 0.0, 0.005, "paper")
    rng = np.random.default_rng(1)
    cases = {"noise": (lambda k: 0.0, False),
             "pick-up": (lambda k: 0.2 * np.sin(2 * np.pi * 20 * k * 0.005), True),
             "jump": (lambda k: 0.5 * (k >= 100), True)}
    for name, (signal, expect) in cases.items():
        mon = PlausibilityMonitor(model, cfg.safety, cfg.estimator)
        mon.reset(0.0, model.u_bar_v)
        reasons = [mon.check(0.01 * float(rng.standard_normal()) + float(signal(k)),
                             model.u_bar_v) for k in range(400)]
        hits = [r for r in reasons if r]
        assert bool(hits) == expect, (name, hits[:1])
        if expect:
            assert hits[0].startswith("implausible reading: "), hits[0]


# ------------------------------------------------------------ sample age


def test_delayed_samples_fault_on_their_age() -> None:
    s = run({"hal.sim.fault": "delay", "hal.sim.fault_after_s": 2.0})
    assert s.exit_code == EXIT_FAULT
    assert s.supervisor.fault_reason.startswith("sample age: 20.0 ms"), s.supervisor.fault_reason
    assert 2.0 < fault_time_s(s) <= 2.0 + 4 * 0.005 + 1e-9


def test_sample_to_command_starts_at_the_arrival_not_at_the_sampling_time() -> None:
    """A delayed sample is old (its ``t_ns``, on which the age fault is judged) but arrived
    now (``rx_ns``): ``sample_to_command_us`` measures from the arrival. In virtual time
    the command is written at the instant of the read, so it is 0 for every fresh sample,
    before the delay and during it, while the age reaches the fault's 20 ms."""
    s = run({"hal.sim.fault": "delay", "hal.sim.fault_after_s": 2.0})
    assert s.supervisor.fault_reason.startswith("sample age: 20.0 ms")
    n = s.stats.count
    assert n <= s.stats.capacity  # the whole run is in the ring
    s2c = s.stats.col["sample_to_command_us"][:n]
    t_s = s.stats.col["t_s"][:n]
    fresh = ~np.isnan(s2c)
    assert np.count_nonzero(fresh & (t_s > 2.0)) >= 3  # delayed samples were commanded on
    assert fresh.sum() > 300 and np.all(s2c[fresh] == 0.0), np.unique(s2c[fresh])[:5]


# ------------------------------------------------------------ every configured fault


CASES = {  # kind: (reason prefix, latest fault time after the injection at 2 s)
    "stuck": ("stuck sensor", 2.1),  # noise-free: at the next move of the coil (4 s step)
    "nan": ("sensor: 3 consecutive bad samples", 0.015),
    "out_of_range": ("sensor: 3 consecutive bad samples", 0.015),
    "stale": ("stale data", 0.025),
    "invalid": ("sensor: 3 consecutive bad samples", 0.015),
    "read_error": ("HAL read error x3", 0.015),
    "write_error": ("HAL write error", 0.005),
    "delay": ("sample age", 0.02),
}


@pytest.mark.parametrize("kind", list(CASES))
def test_every_configured_sim_fault_ends_safe_with_its_reason(kind: str) -> None:
    s = run({"hal.sim.fault": kind, "hal.sim.fault_after_s": 2.0})
    reason, within_s = CASES[kind]
    assert s.exit_code == EXIT_FAULT
    assert s.supervisor.fault_reason.startswith(reason), s.supervisor.fault_reason
    assert 2.0 - 0.0051 <= fault_time_s(s) <= 2.0 + within_s + 1e-9
    assert s.supervisor.state == SAFE and RAMP_DOWN in s.stats.retained("state")
    assert s.stats.retained("u_v")[-1] == -3.0


def test_a_fault_with_a_duration_ends() -> None:
    s = run({"hal.sim.fault": "stale", "hal.sim.fault_after_s": 2.0,
             "hal.sim.fault_duration_s": 0.01})  # 2 stale samples: bridged
    assert s.exit_code == EXIT_OK, s.supervisor.fault_reason


def test_stuck_sensor_from_the_cli_exits_4_with_its_reason(tmp_path: Path) -> None:
    cfg = tmp_path / "stuck.toml"
    cfg.write_text('[hal.sim]\nfault = "stuck"\nfault_after_s = 2\n'
                   "[telemetry]\nenabled = false\n")
    stats = tmp_path / "stats.json"
    r = subprocess.run([*EXE, "run", "--config", str(cfg), "--clock", "virtual", "--duration",
                        "6", "--quiet", "--stats-json", str(stats)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == EXIT_FAULT, r.stdout + r.stderr
    d = json.loads(stats.read_text())
    assert d["faults"][0].startswith("stuck sensor: ") and d["final_state"] == "safe"


# ------------------------------------------------------------ a rig that does not answer


class _Silent:
    """A device that opens and never delivers a sample (a rig still booting)."""

    name = "silent"

    def __init__(self) -> None:
        from hal.base import STATUS_STALE

        self.stale = STATUS_STALE
        self.writes = 0

    def open(self) -> None: ...

    def close(self) -> None: ...

    def read(self, out: object) -> None:
        out.status = self.stale  # type: ignore[attr-defined]

    def write(self, u_v: float) -> None:
        self.writes += 1

    def counters(self) -> dict[str, int]:
        return {}


def test_rig_not_answering_waits_start_timeout_then_exits_3() -> None:
    cfg = with_overrides(Config(), {"safety.start_timeout_s": 0.5})
    s = build_session(cfg, "virtual", 5.0, device=_Silent())  # type: ignore[arg-type]
    s.run()
    assert s.supervisor.fault_reason.startswith("rig not answering: no valid sample within 0.5 s")
    assert s.exit_code == EXIT_DEVICE
    assert 0.5 <= fault_time_s(s) <= 0.5 + 0.0051
    assert summarise(s)["final_state"] == "safe"
