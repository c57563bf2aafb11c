"""The simulated rig's plant: RK4 of eq. (3) with its two mechanical stops, in C or Python.

:class:`~hal.sim.SimRig` spends most of its time integrating the plant from the last read
or write to now (about ten RK4 sub-steps per 5 ms period). Two implementations of one
interface do it:

* :class:`PyPlant`, the reference, in plain Python floats;
* ``hal._simplant.Plant``, the same code in C (``hal/_simplant.c``, built by
  ``pip install`` when a C compiler is there; the package works without it). It performs
  the same IEEE double operations in the same order (compiled with ``-ffp-contract=off``,
  no fast-math), so both give the same trajectory to the last bit (tested).

:func:`make_plant` picks one by ``hal.sim.kernel``: ``"auto"`` (C when built, Python
otherwise), ``"c"`` or ``"python"``.

The plant's state is the attributes ``y`` (sensor volts), ``v`` (V/s), ``on_floor`` and
``stuck`` (the sphere rests on its support / sticks to the magnet), with the counters
``substeps`` and ``floor_contacts``. :meth:`PyPlant.advance` integrates a stretch of the
driver's output ``u(e)`` (``e`` in s since the last command): a ramp from ``u_from`` at
``rate`` V/s until ``dur_s``, then ``u_target``. The integration splits at the ramp's end,
so the input is smooth within every RK4 step.
"""

from __future__ import annotations

import math
from typing import Protocol

#: ``hal.sim.kernel`` choices (:func:`make_plant`).
KERNEL_CHOICES = ("auto", "c", "python")
#: Gap (in sensor volts) below which the sphere counts as touching the magnet.
MAGNET_CONTACT_V = 1e-9
#: The extension's ABI this module speaks (``_simplant.c``'s ``ABI``).
ABI = 1


class Plant(Protocol):
    """What :class:`~hal.sim.SimRig` uses of a plant (both implementations)."""

    y: float
    v: float
    on_floor: bool
    stuck: bool
    substeps: int
    floor_contacts: int

    def advance(self, e0_s: float, e1_s: float, u_from_v: float, rate_v_per_s: float,
                dur_s: float, u_target_v: float) -> None: ...


def _load_c() -> tuple[type | None, str]:
    """The extension's ``Plant`` type and ``""``, or ``None`` and why it is not usable."""
    try:
        from hal import _simplant  # type: ignore[attr-defined]
    except ImportError as e:
        return None, (f"the compiled simulated plant is not built ({e}); install with a C "
                      "compiler (apt-get install gcc), then pip install -e . again")
    if getattr(_simplant, "ABI", None) != ABI:
        return None, (f"the compiled simulated plant is stale (ABI "
                      f"{getattr(_simplant, 'ABI', '?')}, expected {ABI}); rebuild it with "
                      "pip install -e .")
    plant: type = _simplant.Plant
    return plant, ""


_C_PLANT, C_MISSING = _load_c()
#: True when the compiled plant is importable and current.
C_AVAILABLE = _C_PLANT is not None


class PyPlant:
    """The plant in Python floats (the reference of the compiled ``Plant``).

    Parameters
    ----------
    cg : ``gamma g`` in V/s^2 (gravity in sensor units).
    ck : ``K gamma^3 / m`` in V^3 / (A^2 s^2) (the magnet's pull per ``i^2 / (y - y0)^2``).
    rho, i0 : the driver's current ``i = max(rho u + i0, 0)`` in A/V and A.
    y0 : the magnet's face in sensor volts (zero gap).
    floor_v : the support in sensor volts (``math.inf``: none).
    max_step_s : largest RK4 sub-step in s.
    y, v : initial position (V) and speed (V/s).
    on_floor : the sphere starts resting on its support.
    """

    __slots__ = (
        "cg",
        "ck",
        "floor_contacts",
        "floor_v",
        "i0",
        "max_step_s",
        "on_floor",
        "rho",
        "stuck",
        "substeps",
        "v",
        "y",
        "y0",
    )

    def __init__(self, cg: float, ck: float, rho: float, i0: float, y0: float,
                 floor_v: float, max_step_s: float, y: float, v: float,
                 on_floor: bool) -> None:
        self.cg, self.ck, self.rho, self.i0, self.y0 = cg, ck, rho, i0, y0
        self.floor_v, self.max_step_s = floor_v, max_step_s
        self.y, self.v = float(y), float(v)
        self.on_floor, self.stuck = bool(on_floor), False
        self.substeps = 0
        self.floor_contacts = 0

    def advance(self, e0_s: float, e1_s: float, u_from_v: float, rate_v_per_s: float,
                dur_s: float, u_target_v: float) -> None:
        """Integrate from ``e0_s`` to ``e1_s`` (s since the command) under the driver's
        ramp from ``u_from_v`` at ``rate_v_per_s`` until ``dur_s``, then ``u_target_v``."""
        if e0_s < dur_s:
            seg = e1_s if e1_s < dur_s else dur_s
            self.integrate(seg - e0_s, u_from_v + rate_v_per_s * e0_s, rate_v_per_s)
            e0_s = seg
        if e1_s > e0_s:
            self.integrate(e1_s - e0_s, u_target_v, 0.0)

    def integrate(self, dt_s: float, u0: float, rate: float) -> None:
        """RK4 over ``dt_s`` seconds with the input ``u0 + rate * s`` (``s`` from 0).

        With a constant input (``rate == 0``, the usual case between slew ramps) the
        squared currents are the same at every stage and are computed once: the same
        floating-point operations as the general path, so the same trajectory.
        """
        n = math.ceil(dt_s / self.max_step_s - 1e-9)
        if n < 1:
            n = 1
        h = dt_s / n
        hh = 0.5 * h
        h6 = h / 6.0
        cg, ck, rho, i0, y0 = self.cg, self.ck, self.rho, self.i0, self.y0
        floor = self.floor_v
        contact = MAGNET_CONTACT_V
        y, v = self.y, self.v
        on_floor, stuck = self.on_floor, self.stuck
        self.substeps += n
        const = rate == 0.0
        if const:
            ia = rho * u0 + i0
            ia2 = im2 = ib2 = ia * ia if ia > 0.0 else 0.0
        for j in range(0 if stuck else n):
            if not const:
                ua = u0 + rate * (j * h)
                ia = rho * ua + i0
                ia2 = ia * ia if ia > 0.0 else 0.0
                im = rho * (ua + rate * hh) + i0
                im2 = im * im if im > 0.0 else 0.0
                ib = rho * (ua + rate * h) + i0
                ib2 = ib * ib if ib > 0.0 else 0.0
            if on_floor:
                d = floor - y0
                if cg - ck * ia2 / (d * d) >= 0.0:
                    continue  # gravity wins: stays on the support
                on_floor = False
            d = y - y0
            if d <= contact:
                stuck = True
                break
            k1v = cg - ck * ia2 / (d * d)
            y2 = y + hh * v
            v2 = v + hh * k1v
            d = y2 - y0
            if d <= contact:
                stuck = True
                break
            k2v = cg - ck * im2 / (d * d)
            y3 = y + hh * v2
            v3 = v + hh * k2v
            d = y3 - y0
            if d <= contact:
                stuck = True
                break
            k3v = cg - ck * im2 / (d * d)
            y4 = y + h * v3
            v4 = v + h * k3v
            d = y4 - y0
            if d <= contact:
                stuck = True
                break
            k4v = cg - ck * ib2 / (d * d)
            y = y + h6 * (v + 2.0 * v2 + 2.0 * v3 + v4)
            v = v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            if y - y0 <= contact:
                stuck = True
                break
            if y >= floor:
                y = floor
                v = 0.0
                on_floor = True
                self.floor_contacts += 1
        if stuck:
            y = y0
            v = 0.0
            on_floor = False
        self.y, self.v = y, v
        self.on_floor, self.stuck = on_floor, stuck


def make_plant(kernel: str, cg: float, ck: float, rho: float, i0: float, y0: float,
               floor_v: float, max_step_s: float, y: float, v: float,
               on_floor: bool) -> Plant:
    """The plant for ``kernel`` (:data:`KERNEL_CHOICES`; the parameters as :class:`PyPlant`'s).

    Raises
    ------
    ValueError
        ``kernel`` is not a choice, or is ``"c"`` and the extension is not built.
    """
    if kernel not in KERNEL_CHOICES:
        raise ValueError(f"kernel={kernel!r}: expected one of {KERNEL_CHOICES}")
    if kernel == "c" and _C_PLANT is None:
        raise ValueError(f"kernel='c': {C_MISSING}")
    cls = PyPlant if kernel == "python" or _C_PLANT is None else _C_PLANT
    plant: Plant = cls(cg, ck, rho, i0, y0, floor_v, max_step_s, y, v, on_floor)
    return plant
