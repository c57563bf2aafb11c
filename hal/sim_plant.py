"""The simulated rig's plant: RK4 of eq. (3) with its two mechanical stops, compiled.

:class:`~hal.sim.SimRig` spends most of its time integrating the plant from the last read
or write to now (about ten RK4 sub-steps per 5 ms period). The physics is
``firmware/host/plant.c``, the plant of the firmware's host build too, compiled into the
extension ``hal._simplant`` by ``pip install`` (a C compiler is needed; importing this
module without a current build is an :class:`ImportError` that says what to do). Its
reference in Python floats is ``tests/plant_reference.py``: the same IEEE double
operations in the same order (built with ``-ffp-contract=off``, no fast-math), so the same
trajectory to the last bit (tested).

The plant's state is the attributes ``y`` (sensor volts), ``v`` (V/s), ``on_floor`` and
``stuck`` (the sphere rests on its support / sticks to the magnet), with the counters
``substeps`` and ``floor_contacts``. :meth:`Plant.advance` integrates a stretch of the
driver's output ``u(e)`` (``e`` in s since the last command): a ramp from ``u_from`` at
``rate`` V/s until ``dur_s``, then ``u_target`` (split at the ramp's end: module
:mod:`hal.sim`, "Actuator").

``Plant(cg, ck, rho, i0, y0, floor_v, max_step_s, y, v, on_floor)``:

- ``cg``: ``gamma g`` in V/s^2 (gravity in sensor units);
- ``ck``: ``K gamma^3 / m`` in V^3 / (A^2 s^2) (the magnet's pull per ``i^2 / (y - y0)^2``);
- ``rho``, ``i0``: the driver's current ``i = max(rho u + i0, 0)`` in A/V and A;
- ``y0``: the magnet's face in sensor volts (zero gap); ``floor_v``: the support in sensor
  volts (``math.inf``: none);
- ``max_step_s``: largest RK4 sub-step in s (a ``ValueError`` unless > 0);
- ``y``, ``v``, ``on_floor``: the initial position (V), speed (V/s) and whether the sphere
  starts resting on its support.
"""

from __future__ import annotations

from typing import Any

#: The extension's ABI this module speaks (``_simplant.c``'s ``ABI``).
ABI = 1
_REBUILD = "install a C compiler (apt-get install gcc), then pip install -e . again"


def _load() -> Any:
    """The extension's ``Plant`` type; :class:`ImportError` when it is missing or stale."""
    try:
        from hal import _simplant  # type: ignore[attr-defined]
    except ImportError as e:
        raise ImportError(f"the compiled simulated plant hal._simplant is not built ({e}); "
                          f"{_REBUILD}") from e
    if getattr(_simplant, "ABI", None) != ABI:
        raise ImportError(f"the compiled simulated plant hal._simplant is stale (ABI "
                          f"{getattr(_simplant, 'ABI', '?')}, expected {ABI}); {_REBUILD}")
    return _simplant.Plant


#: The compiled plant (its arguments: the module docstring).
Plant = _load()
