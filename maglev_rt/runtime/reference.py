"""The reference: a profile of steps in time, overridden by runtime setpoint commands; a step
larger than ``[reference] max_jump_v`` jumps that far and ramps the rest at
``rate_limit_v_per_s`` (a large step on a mismatched rig overshoots far less; the small steps
of a profile stay steps: docs/robustness.md).

Excitation signals for identification (``[reference] kind = "prbs" | "sine" | "chirp"``)
are computed per cycle (:class:`Excitation`), sample ``k`` of the loop period from
``k`` periods on, so a signal of any duration takes no memory and the loop reads every kind
the same way, without allocating.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


def make_reference(ref: Any, period_s: float) -> Reference:
    """The :class:`Reference` of a ``[reference]`` table (built once, before the loop)."""
    if ref.kind == "steps":
        return Reference([(s.t_s, s.r_v) for s in ref.profile], ref.repeat,
                         ref.rate_limit_v_per_s, ref.max_jump_v)
    return Excitation(ref, period_s)


class Reference:
    """Piecewise-constant reference ``r(t)``.

    Parameters
    ----------
    steps : ``(t_s, r_v)`` pairs, ``t_s`` strictly increasing from >= 0; before the first
        step the reference is the first value.
    repeat : restart the profile after its last step (period = last ``t_s``, needs > 0).
    rate_v_per_s : a new value of the profile (or a setpoint) farther than ``max_jump_v``
        from the reference in force is reached by a jump of ``max_jump_v`` and a ramp at
        this rate, V/s (0: every step as it is).
    max_jump_v : the largest change taken at once, V.

    A setpoint command (:attr:`override_v`, set on another thread, validated there)
    overrides the profile from the next cycle on; the profile does not resume.
    """

    def __init__(self, steps: Sequence[tuple[float, float]], repeat: bool = False,
                 rate_v_per_s: float = 0.0, max_jump_v: float = 0.0) -> None:
        if not steps:
            raise ValueError("reference profile needs at least one step")
        self.times_s = [float(t) for t, _ in steps]
        self.values_v = [float(r) for _, r in steps]
        self.repeat = repeat and self.times_s[-1] > 0.0
        self._i = 0
        self._cycle_s = self.times_s[-1]
        self.override_v = math.nan  # written by the control-socket thread
        self.rate_v_per_s = float(rate_v_per_s)
        self.max_jump_v = float(max_jump_v)
        self._out_v = math.nan  # the rate limit's last value (NaN: no call yet)
        self._out_t_s = 0.0
        self._target_v = math.nan  # the value it is heading for

    def value(self, t_s: float) -> float:
        """Reference at ``t_s`` (called with non-decreasing times; no allocation)."""
        o = self.override_v
        target = o if o == o else self._sample(t_s)  # o == o: not NaN
        rate = self.rate_v_per_s
        if rate <= 0.0:
            return target
        last = self._out_v
        if last == last:
            step = rate * (t_s - self._out_t_s)
            if target != self._target_v:  # a new value: up to max_jump_v at once
                self._target_v = target
                step += self.max_jump_v
            target = (last + step if target > last + step else
                      last - step if target < last - step else target)
        else:
            self._target_v = target
        self._out_v = target
        self._out_t_s = t_s
        return target

    def _sample(self, t_s: float) -> float:
        if self.repeat:
            t_s = t_s % self._cycle_s
            if t_s < self.times_s[self._i]:
                self._i = 0
        times = self.times_s
        i = self._i
        while i + 1 < len(times) and t_s >= times[i + 1]:
            i += 1
        self._i = i
        return self.values_v[i]


class Excitation(Reference):
    """An excitation sampled every ``period_s``, computed per cycle.

    Sample ``k`` (``k < n = n_start + n_sig``, ``n_start = round(start_s / period_s)``,
    ``n_sig = max(1, round(duration_s / period_s))``) holds from ``k`` periods on (a hair
    early, 1 ns: the loop's time of cycle ``k`` is ``k`` periods) and the last one after the
    end; with ``repeat`` the cycle is ``n`` periods (less that hair). It is
    ``operating_point_v`` for the first ``n_start`` samples, then at ``t = j period_s``:

    - ``"prbs"``: +-``amplitude_v`` about the operating point, a random binary signal of
      bit time ``1/(2 f_high)`` whose level is held for a random number of bits, uniform in
      ``1 .. max(1, round(f_high / f_low))`` (so no hold is longer than ``1/(2 f_low)``):
      power spread over the band; seeded (``numpy.random.default_rng(seed)``: the first
      level, then each hold, drawn as the signal reaches it);
    - ``"sine"``: ``amplitude_v sin(2 pi frequency_hz t)``;
    - ``"chirp"``: a logarithmic sweep from ``f_low`` to ``f_high`` over ``duration_s``.

    ``ref`` is the ``[reference]`` table (its ``kind`` one of those).
    """

    def __init__(self, ref: Any, period_s: float) -> None:
        self.kind, self.period_s, self._seed = ref.kind, float(period_s), ref.seed
        self.n_start = round(ref.start_s / period_s)
        self.n = self.n_start + max(1, round(ref.duration_s / period_s))
        # one step: the operating point, and the end of a repeated cycle
        super().__init__([(self.n * self.period_s - 1e-9, float(ref.operating_point_v))],
                         ref.repeat)
        self.op_v, self.amp_v, self.f_hz = self.values_v[0], ref.amplitude_v, ref.frequency_hz
        self.f_lo, f_hi = float(ref.band_hz[0]), float(ref.band_hz[1])
        self._k = math.log(f_hi / self.f_lo) / ref.duration_s  # the chirp's log rate, 1/s
        self._bit = max(1, round(1.0 / (2.0 * f_hi * period_s)))
        self._max_bits = max(1, round(f_hi / self.f_lo))
        self._from = math.inf  # prbs: the current hold [_from, _to) of level _level

    def _sample(self, t_s: float) -> float:
        if self.repeat:
            t_s = t_s % self._cycle_s
        p = self.period_s
        k = int((t_s + 1e-9) / p)  # the last sample due by t_s (max(0, k p - 1e-9) <= t_s)
        k += 1 if (k + 1) * p - 1e-9 <= t_s else -1 if k and k * p - 1e-9 > t_s else 0
        j = min(max(k, 0), self.n - 1) - self.n_start
        if j < 0:
            return self.op_v
        if self.kind == "prbs":
            return self.op_v + self._prbs(j) * self.amp_v
        t = j * p
        if self.kind == "sine":
            return self.op_v + self.amp_v * float(np.sin(2.0 * math.pi * self.f_hz * t))
        phase = 2.0 * math.pi * self.f_lo * float(np.expm1(self._k * t)) / self._k
        return self.op_v + self.amp_v * float(np.sin(phase))

    def _prbs(self, j: int) -> float:
        """The level (+-1) at signal sample ``j``: the holds drawn in order (from the seed
        again when ``j`` goes back, as a repeat does)."""
        if j < self._from:
            self._rng = np.random.default_rng(self._seed)
            self._level = -1.0 if self._rng.random() < 0.5 else 1.0  # flipped at once below
            self._from = self._to = 0
        while j >= self._to:
            self._level, self._from = -self._level, self._to
            self._to += self._bit * int(self._rng.integers(1, self._max_bits + 1))
        return self._level
