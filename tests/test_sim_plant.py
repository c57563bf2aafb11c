"""The simulated rig's compiled plant (``firmware/host/plant.c`` in ``hal._simplant``)
against its Python reference (``tests/plant_reference.py``).

Both must give the same trajectory to the last bit (the same IEEE operations in the same
order) through every branch: constant inputs and ramps, the support (a landing, a rest, a
lift-off), the magnet (sticking for good); a closed-loop run must be the same run with
either; bad arguments raise, never crash; a call allocates nothing; and a stale build is an
ImportError that says how to rebuild.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from hal import sim_plant
from hal.sim_plant import Plant
from maglev_rt.config import Config, with_overrides
from tests.conftest import default_device, kept_bytes
from tests.plant_reference import PyPlant


def _pair(y: float = 0.0, v: float = 0.0, on_floor: bool = False) -> tuple:
    p = default_device("sim")._plant  # the rig's precomputed constants, the nominal plant
    args = (p.cg, p.ck, p.rho, p.i0, p.y0, p.floor_v, p.max_step_s, y, v, on_floor)
    return Plant(*args), PyPlant(*args)


def _state(p: Any) -> tuple:
    """The state, floats as their bits (``==`` would take -0.0 for 0.0)."""
    return p.y.hex(), p.v.hex(), p.on_floor, p.stuck, p.substeps, p.floor_contacts


def test_c_and_python_plants_agree_to_the_last_bit_on_random_inputs() -> None:
    """5,000 stretches of random length (0 to 12 ms), start and ramp, from the support:
    the sphere lifts off, lands, rests; every state is equal, not close."""
    rng = np.random.default_rng(7)
    c, py = _pair(y=2.5, on_floor=True)
    seen = set()
    for _ in range(5000):
        e0 = float(rng.uniform(0.0, 0.004))
        e1 = e0 + float(rng.uniform(0.0, 0.012))
        u_from = float(rng.uniform(-3.0, 5.0))
        rate = float(rng.choice([0.0, 50.0, -50.0]))
        dur = float(rng.uniform(0.0, 0.01))
        u_target = float(rng.uniform(-1.0, 3.0))
        c.advance(e0, e1, u_from, rate, dur, u_target)
        py.advance(e0, e1, u_from, rate, dur, u_target)
        assert _state(c) == _state(py)
        seen.add((c.on_floor, c.stuck))
        if c.stuck:  # start again, from the support
            c, py = _pair(y=2.5, on_floor=True)
    assert (True, False) in seen and (False, False) in seen  # rested and flew


def test_c_and_python_plants_stick_to_the_magnet_alike() -> None:
    c, py = _pair(y=0.0)
    for p in (c, py):
        p.advance(0.0, 0.2, 5.0, 0.0, 0.0, 5.0)  # full coil: pulled up to the magnet
    assert c.stuck and py.stuck
    assert _state(c) == _state(py)
    assert c.y == c.y0 and c.v == 0.0
    before = c.substeps
    c.advance(0.0, 0.01, -3.0, 0.0, 0.0, -3.0)  # stuck for good: no more motion
    assert c.stuck and c.y == c.y0 and c.substeps > before


def test_a_closed_loop_run_is_the_same_run_with_either_plant() -> None:
    """The daemon's loop on the virtual clock from the support, with noise, once with the
    rig's compiled plant and once with the reference in its place: the recorded positions
    and commands of both runs are equal."""
    from maglev_rt.runtime.session import build_session

    runs = {}
    for plant in ("c", "python"):
        cfg = with_overrides(Config(), {"hal.sim.noise_std_v": 0.01, "hal.sim.initial_y_v": 2.5})
        s = build_session(cfg, "virtual", 3.0)
        assert s.device.kernel_name == "c"
        if plant == "python":
            c = s.device._plant
            s.device._plant = PyPlant(c.cg, c.ck, c.rho, c.i0, c.y0, c.floor_v, c.max_step_s,
                                      c.y, c.v, c.on_floor)
        s.run()
        assert isinstance(s.device._plant, PyPlant) == (plant == "python")
        runs[plant] = (s.stats.retained("y_v"), s.stats.retained("u_v"))
        s.device.close()
    (yc, uc), (yp, up) = runs["c"], runs["python"]
    assert yc.size > 500
    assert yc.tobytes() == yp.tobytes() and uc.tobytes() == up.tobytes()  # bit for bit


def test_the_c_plant_rejects_bad_arguments_with_an_error() -> None:
    c, _ = _pair()
    with pytest.raises(TypeError, match="takes 6 arguments"):
        c.advance(0.0, 0.001)
    with pytest.raises(TypeError):
        c.advance(0.0, 0.001, "1", 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="no finite step count"):
        c.integrate(math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="no finite step count"):
        c.integrate(math.inf, 0.0, 0.0)
    with pytest.raises(ValueError, match="max_step_s must be > 0"):
        Plant(1.0, 1.0, 1.0, 0.0, -1.0, math.inf, 0.0, 0.0, 0.0, False)
    c.advance(0, 1e-3, 1, 0, 0, 1)  # ints are numbers too
    assert math.isfinite(c.y)


def test_the_c_plant_allocates_nothing() -> None:
    """What 2,000 calls keep is the loop's own int (constant), and 8,000 keep no more."""
    c, _ = _pair()
    for _ in range(10):
        c.advance(0.0, 0.005, 0.5, 50.0, 0.002, 0.6)
    kept = [kept_bytes(lambda: c.advance(0.0, 0.005, 0.5, 50.0, 0.002, 0.6), n)
            for n in (2000, 8000)]
    assert kept[0] <= 64 and kept[1] <= kept[0], kept


def test_the_rig_integrates_with_the_compiled_plant_only() -> None:
    rig = default_device("sim")
    assert rig.kernel_name == "c" and not isinstance(rig._plant, PyPlant)


def test_a_stale_plant_build_is_refused(monkeypatch) -> None:
    from hal import _simplant  # type: ignore[attr-defined]

    monkeypatch.setattr(_simplant, "ABI", sim_plant.ABI - 1)
    with pytest.raises(ImportError, match=r"stale \(ABI 0, expected 1\).*pip install -e \."):
        sim_plant._load()


def test_a_missing_plant_build_says_how_to_build_it(monkeypatch) -> None:
    import sys

    import hal

    monkeypatch.delattr(hal, "_simplant")
    monkeypatch.setitem(sys.modules, "hal._simplant", None)  # the import fails
    with pytest.raises(ImportError, match=r"not built .*C compiler.*pip install -e \."):
        sim_plant._load()


def test_both_plants_are_exact_where_they_must_be() -> None:
    """Without the magnet's pull a sphere released at rest falls ``gamma g t^2 / 2`` (RK4 is
    exact for it), and lands on the support."""
    g = 9.81 * 100.0  # gamma g, V/s^2
    for plant in (Plant, PyPlant):
        p = plant(g, 0.0, 1.0, 0.0, -1.0, math.inf, 5e-4, 0.0, 0.0, False)
        p.advance(0.0, 0.01, 0.0, 0.0, 0.0, 0.0)
        assert p.substeps == 20
        assert p.y == pytest.approx(0.5 * g * 0.01**2, rel=1e-12)
        assert p.v == pytest.approx(g * 0.01, rel=1e-12)
        landing = plant(g, 0.0, 1.0, 0.0, -1.0, 0.02, 5e-4, 0.0, 0.0, False)
        landing.advance(0.0, 0.05, 0.0, 0.0, 0.0, 0.0)
        assert landing.on_floor and landing.y == 0.02 and landing.v == 0.0
        assert landing.floor_contacts == 1
