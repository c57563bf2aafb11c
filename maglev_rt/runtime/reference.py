"""The reference: a profile of steps in time, overridden by runtime setpoint commands.

Excitation signals for identification (``[reference] kind = "prbs" | "sine" | "chirp"``)
are sampled once, before the loop, at the loop period (:func:`excitation_samples`) and
become a profile of one step per sample, so the loop reads every kind the same way, without
allocating.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Reference kinds (``reference.kind``).
KINDS = ("steps", "prbs", "sine", "chirp")


def excitation_samples(kind: str, period_s: float, operating_point_v: float,
                       amplitude_v: float, band_hz: tuple[float, float], frequency_hz: float,
                       start_s: float, duration_s: float, seed: int) -> NDArray[np.float64]:
    """The excitation sampled every ``period_s``: (n,) V, ``n = round((start + duration) /
    period)``.

    The signal is ``operating_point_v`` for ``start_s``, then for ``duration_s``:

    - ``"prbs"``: +-``amplitude_v`` about the operating point, a random binary signal of
      bit time ``1/(2 f_high)`` whose level is held for a random number of bits, uniform in
      ``1 .. max(1, round(f_high / f_low))`` (so no hold is longer than ``1/(2 f_low)``):
      power spread over the band; seeded (``numpy.random.default_rng(seed)``);
    - ``"sine"``: ``amplitude_v sin(2 pi frequency_hz t)``;
    - ``"chirp"``: a logarithmic sweep from ``f_low`` to ``f_high`` over ``duration_s``.
    """
    n_start = round(start_s / period_s)
    n_sig = max(1, round(duration_s / period_s))
    out = np.full(n_start + n_sig, float(operating_point_v))
    t = np.arange(n_sig) * period_s
    f_lo, f_hi = float(band_hz[0]), float(band_hz[1])
    if kind == "prbs":
        rng = np.random.default_rng(seed)
        bit = max(1, round(1.0 / (2.0 * f_hi * period_s)))
        max_bits = max(1, round(f_hi / f_lo))
        sig = np.empty(n_sig)
        i, level = 0, 1.0 if rng.random() < 0.5 else -1.0
        while i < n_sig:
            hold = bit * int(rng.integers(1, max_bits + 1))
            sig[i:i + hold] = level
            level = -level
            i += hold
        sig *= amplitude_v
    elif kind == "sine":
        sig = amplitude_v * np.sin(2.0 * math.pi * frequency_hz * t)
    elif kind == "chirp":
        k = math.log(f_hi / f_lo) / duration_s
        phase = 2.0 * math.pi * f_lo * np.expm1(k * t) / k
        sig = amplitude_v * np.sin(phase)
    else:
        raise ValueError(f"excitation kind {kind!r}: expected one of {KINDS[1:]}")
    out[n_start:] += sig
    return out


def make_reference(ref: Any, period_s: float) -> Reference:
    """The :class:`Reference` of a ``[reference]`` table (built once, before the loop)."""
    if ref.kind == "steps":
        return Reference([(s.t_s, s.r_v) for s in ref.profile], ref.repeat)
    r = excitation_samples(ref.kind, period_s, ref.operating_point_v, ref.amplitude_v,
                           tuple(ref.band_hz), ref.frequency_hz, ref.start_s, ref.duration_s,
                           ref.seed)
    # sample k from k periods on (a hair early: the loop's time of cycle k is k * period)
    steps = [(max(0.0, k * period_s - 1e-9), float(v)) for k, v in enumerate(r)]
    if ref.repeat:  # the last step marks the end of a cycle and takes the place of the first
        steps.append((len(r) * period_s - 1e-9, float(r[0])))
    return Reference(steps, ref.repeat)


class Reference:
    """Piecewise-constant reference ``r(t)``.

    Parameters
    ----------
    steps : ``(t_s, r_v)`` pairs, ``t_s`` strictly increasing from >= 0; before the first
        step the reference is the first value.
    repeat : restart the profile after its last step (period = last ``t_s``, needs > 0).

    A setpoint command (:meth:`command`, from another thread) overrides the profile from
    the next cycle on; the profile does not resume.
    """

    def __init__(self, steps: Sequence[tuple[float, float]], repeat: bool = False) -> None:
        if not steps:
            raise ValueError("reference profile needs at least one step")
        self.times_s = [float(t) for t, _ in steps]
        self.values_v = [float(r) for _, r in steps]
        self.repeat = repeat and self.times_s[-1] > 0.0
        self._i = 0
        self._cycle_s = self.times_s[-1]
        self.override_v = math.nan  # written by the control-socket thread

    def command(self, r_v: float) -> None:
        """Set a new setpoint (already validated by the caller)."""
        self.override_v = r_v

    def value(self, t_s: float) -> float:
        """Reference at ``t_s`` (called with non-decreasing times; no allocation)."""
        o = self.override_v
        if o == o:  # not NaN
            return o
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
