"""The configuration is the single source of every default.

Constructors below the config layer (``hal``, ``maglev_rt.control``) cannot import the
config, so they keep keyword defaults for scripting and tests; this test compares every
default they have left with the config key it stands for. A constructor parameter that
defaults to ``None`` means "take the configured value" and is not compared.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable
from typing import Any

import pytest

import hal.can
import hal.daq
import hal.serial
import hal.sim
from hal.emulator import EmulatorOptions
from maglev_rt.config import Config
from maglev_rt.control.estimator import KalmanEstimator
from maglev_rt.control.mpc import MpcSettings
from maglev_rt.runtime.supervisor import SafetyLimits

C = Config()

#: (constructor, {parameter: the config value it stands for}); parameters that share the
#: name of a key of the listed sections are added automatically.
PAIRS: list[tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]] = [
    (hal.serial.SerialRig, (C.hal.serial,), {}),
    (hal.can.CanRig, (C.hal.can,), {}),
    (hal.daq.DaqRig, (C.hal.daq,), {}),
    (hal.sim.SimRig, (C.hal.sim, C.rig), {"period_s": C.loop.period_s}),
    (EmulatorOptions, (C.hal.sim,), {"period_s": C.loop.period_s,
                                     "watchdog_s": C.hal.serial.rig_watchdog_s}),
    (KalmanEstimator, (C.estimator,), {}),
    (MpcSettings, (C.controller,), {"u_min_v": C.rig.u_min_v, "u_max_v": C.rig.u_max_v}),
    (SafetyLimits, (C.safety,), {}),
]


def _cases() -> list[tuple[str, Any, Any]]:
    out = []
    for ctor, sections, explicit in PAIRS:
        params = inspect.signature(ctor).parameters
        wanted = dict(explicit)
        for sec in sections:
            for f in dataclasses.fields(sec):
                if f.name in params and f.name not in wanted:
                    wanted[f.name] = getattr(sec, f.name)
        for name, value in wanted.items():
            default = params[name].default
            if default is inspect.Parameter.empty or default is None:
                continue
            out.append((f"{ctor.__qualname__}.{name}", default, value))
    return out


CASES = _cases()


def test_there_is_something_to_compare() -> None:
    assert len(CASES) > 40


@pytest.mark.parametrize(("where", "default", "configured"), CASES, ids=[c[0] for c in CASES])
def test_constructor_default_agrees_with_the_config(where: str, default: Any,
                                                    configured: Any) -> None:
    assert default == configured, f"{where} defaults to {default!r}, the config to {configured!r}"
