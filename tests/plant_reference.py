"""The simulated plant in Python floats: the oracle of the compiled one (``hal._simplant``).

Test-only. :class:`PyPlant` performs the IEEE double operations of
``firmware/host/plant.c`` in the same order, so with the extension built without fused
multiply-add (``-ffp-contract=off``) and fast-math both give the same trajectory to the last
bit (``tests/test_sim_plant.py``). The state and :meth:`PyPlant.advance` are
:class:`hal.sim_plant.Plant`'s.
"""

from __future__ import annotations

import math

#: Gap (in sensor volts) below which the sphere counts as touching the magnet (plant.h's).
MAGNET_CONTACT_V = 1e-9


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
