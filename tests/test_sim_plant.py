"""The simulated rig's compiled plant (``hal/_simplant.c``) against its Python reference.

Both must give the same trajectory to the last bit (the same IEEE operations in the same
order) through every branch: constant inputs and ramps, the support (a landing, a rest, a
lift-off), the magnet (sticking for good); a closed-loop run must be the same run with
either; bad arguments raise, never crash; a call allocates nothing; and a missing build is
a clear configuration error for ``hal.sim.kernel = "c"``, not a traceback.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from hal import sim_plant
from hal.sim import SimRig
from hal.sim_plant import PyPlant, make_plant
from maglev_rt.config import Config, with_overrides
from tests.test_qp_kernel import run_cli_without

ROOT = Path(__file__).resolve().parents[1]
needs_c = pytest.mark.requires("sim_plant")


def _pair(y: float = 0.0, v: float = 0.0, on_floor: bool = False) -> tuple:
    rig = SimRig()  # its precomputed constants, the nominal plant
    args = (rig._cg, rig._ck, rig._rho, rig._i0, rig._y0, rig._floor_v, rig.max_step_s,
            y, v, on_floor)
    return make_plant("c", *args), PyPlant(*args)


def _state(p: sim_plant.Plant) -> tuple:
    """The state, floats as their bits (``==`` would take -0.0 for 0.0)."""
    return p.y.hex(), p.v.hex(), p.on_floor, p.stuck, p.substeps, p.floor_contacts


@needs_c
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


@needs_c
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


@needs_c
def test_a_closed_loop_run_is_the_same_run_with_either_plant() -> None:
    """The daemon's loop on the virtual clock from the support, with noise: the recorded
    positions and commands of both runs are equal."""
    from maglev_rt.runtime.session import build_session

    runs = {}
    for kernel in ("c", "python"):
        cfg = with_overrides(Config(), {"hal.sim.kernel": kernel, "hal.sim.noise_std_v": 0.01,
                                        "hal.sim.initial_y_v": 2.5})
        s = build_session(cfg, "virtual", 3.0)
        assert s.device.kernel_name == kernel
        s.run()
        runs[kernel] = (s.stats.retained("y_v"), s.stats.retained("u_v"))
        s.device.close()
    (yc, uc), (yp, up) = runs["c"], runs["python"]
    assert yc.size > 500
    assert yc.tobytes() == yp.tobytes() and uc.tobytes() == up.tobytes()  # bit for bit


@needs_c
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
        make_plant("c", 1.0, 1.0, 1.0, 0.0, -1.0, math.inf, 0.0, 0.0, 0.0, False)
    c.advance(0, 1e-3, 1, 0, 0, 1)  # ints are numbers too
    assert math.isfinite(c.y)


@needs_c
def test_the_c_plant_allocates_nothing() -> None:
    """What 2,000 calls keep is the loop's own int (constant), and 8,000 keep no more."""
    c, _ = _pair()
    for _ in range(10):
        c.advance(0.0, 0.005, 0.5, 50.0, 0.002, 0.6)
    kept = []
    for n in (2000, 8000):
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            for _ in range(n):
                c.advance(0.0, 0.005, 0.5, 50.0, 0.002, 0.6)
            kept.append(tracemalloc.get_traced_memory()[0] - base)
        finally:
            tracemalloc.stop()
    assert kept[0] <= 64 and kept[1] <= kept[0], kept


def test_make_plant_without_the_build_says_why(monkeypatch) -> None:
    monkeypatch.setattr(sim_plant, "_C_PLANT", None)
    monkeypatch.setattr(sim_plant, "C_MISSING", "the compiled simulated plant is not built (t)")
    args = (1.0, 1.0, 1.0, 0.0, -1.0, math.inf, 5e-4, 0.0, 0.0, False)
    assert isinstance(make_plant("auto", *args), PyPlant)
    with pytest.raises(ValueError, match="not built"):
        make_plant("c", *args)
    with pytest.raises(ValueError, match="expected one of"):
        make_plant("fortran", *args)
    with pytest.raises(ValueError, match="expected one of"):
        SimRig(kernel="fortran")


@needs_c
def test_a_stale_plant_build_is_refused(monkeypatch) -> None:
    from hal import _simplant  # type: ignore[attr-defined]

    monkeypatch.setattr(_simplant, "ABI", sim_plant.ABI - 1)
    plant, why = sim_plant._load_c()
    assert plant is None and "stale" in why


def test_the_python_plant_is_the_reference_of_the_rig() -> None:
    """``kernel = "python"`` is what ``SimRig`` integrates with when asked (no build
    needed); the reference's RK4 is exact where it must be: without the magnet's pull a
    sphere released at rest falls ``gamma g t^2 / 2``, and lands on the support."""
    assert SimRig(kernel="python").kernel_name == "python"
    g = 9.81 * 100.0  # gamma g, V/s^2
    p = PyPlant(g, 0.0, 1.0, 0.0, -1.0, math.inf, 5e-4, 0.0, 0.0, False)
    p.advance(0.0, 0.01, 0.0, 0.0, 0.0, 0.0)
    assert p.substeps == 20
    assert p.y == pytest.approx(0.5 * g * 0.01**2, rel=1e-12)
    assert p.v == pytest.approx(g * 0.01, rel=1e-12)
    landing = PyPlant(g, 0.0, 1.0, 0.0, -1.0, 0.02, 5e-4, 0.0, 0.0, False)
    landing.advance(0.0, 0.05, 0.0, 0.0, 0.0, 0.0)
    assert landing.on_floor and landing.y == 0.02 and landing.v == 0.0
    assert landing.floor_contacts == 1


def test_sim_kernel_c_without_the_build_is_a_config_error(tmp_path: Path) -> None:
    """The build hidden from the import system (as on a machine without a compiler):
    ``check-config`` names the key and the reason, exit 2; ``"auto"`` is fine there, and a
    run with it says at start that the plant runs in Python, and its summary names it."""
    hidden = "hal._simplant"
    for value, want in (('"c"', 2), ('"auto"', 0), ('"python"', 0)):
        cfg = tmp_path / f"k{want}{value.strip(chr(34))}.toml"
        cfg.write_text(f"[hal.sim]\nkernel = {value}\n")
        r = run_cli_without(hidden, "check-config", str(cfg))
        assert r.returncode == want, (value, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr
        if want == 2:
            assert "hal.sim.kernel" in r.stderr and "not built" in r.stderr
            assert '"auto" or "python"' in r.stderr
    stats = tmp_path / "s.json"
    r = run_cli_without(hidden, "run", "--config", str(tmp_path / "k0auto.toml"), "--clock",
                        "virtual", "--duration", "0.5", "--quiet", "--no-record",
                        "--stats-json", str(stats))
    assert r.returncode == 0, r.stderr
    assert "the simulated plant runs in Python" in r.stdout + r.stderr
    assert json.loads(stats.read_text())["sim_kernel"] == "python"


@needs_c
def test_with_the_build_the_sim_kernel_c_is_accepted_and_named_in_the_summary(
        tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[hal.sim]\nkernel = \"c\"\n")
    stats = tmp_path / "s.json"
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "run", "--config", str(cfg),
                        "--clock", "virtual", "--duration", "0.5", "--quiet", "--no-record",
                        "--stats-json", str(stats)], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "runs in Python" not in r.stdout + r.stderr
    assert json.loads(stats.read_text())["sim_kernel"] == "c"
