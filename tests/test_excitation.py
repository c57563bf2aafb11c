"""Reference kinds prbs, sine, chirp: the signals, their validation, the loop reading them."""

from __future__ import annotations

import itertools
import math
import tomllib

import numpy as np
import pytest

from maglev_rt.config import Config, ConfigError, parse_config, with_overrides
from maglev_rt.runtime.reference import Reference, make_reference
from maglev_rt.runtime.session import build_session
from tests.conftest import kept_bytes


def _ref(kind: str, period_s: float, op: float, amp: float, band: tuple[float, float],
         f_hz: float, start_s: float, duration_s: float, seed: int, repeat: bool = False):
    return with_overrides(Config(), {
        "controller.model": "derived", "loop.period_s": period_s, "reference.kind": kind,
        "reference.operating_point_v": op, "reference.amplitude_v": amp,
        "reference.band_hz": list(band), "reference.frequency_hz": f_hz,
        "reference.start_s": start_s, "reference.duration_s": duration_s,
        "reference.seed": seed, "reference.repeat": repeat}).reference


def excitation_samples(kind: str, period_s: float, *args: object) -> np.ndarray:
    """The excitation as the loop reads it at cycle k (time k period_s), over its length."""
    ref = _ref(kind, period_s, *args)  # type: ignore[arg-type]
    r = make_reference(ref, period_s)
    n = round(ref.start_s / period_s) + max(1, round(ref.duration_s / period_s))
    return np.array([r.value(k * period_s) for k in range(n)])


def sampled_ahead(kind: str, period_s: float, operating_point_v: float, amplitude_v: float,
                  band_hz: tuple[float, float], frequency_hz: float, start_s: float,
                  duration_s: float, seed: int) -> np.ndarray:
    """The excitation as it was sampled before the loop until it was computed per cycle
    (the oracle of the computed one, to the last bit)."""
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
    else:
        k = math.log(f_hi / f_lo) / duration_s
        sig = amplitude_v * np.sin(2.0 * math.pi * f_lo * np.expm1(k * t) / k)
    out[n_start:] += sig
    return out


def test_the_computed_excitation_is_the_sampled_one_to_the_last_bit() -> None:
    """Every kind, period, repeat, start, length, band and seed: the same values as the
    samples taken ahead (read as a profile of one step per sample, a hair early), at the
    loop's times over three cycles and at jittered times."""
    rng = np.random.default_rng(1)
    for kind, per, rep, start, dur, band, f, seed in itertools.product(
            ("prbs", "sine", "chirp"), (0.005, 0.0031), (False, True), (0.0, 0.5),
            (0.3, 7.3), ((0.5, 5.0), (0.2, 40.0)), (3.3,), (0, 7)):
        args = (0.1, 0.2, band, f, start, dur, seed)
        r = sampled_ahead(kind, per, *args)
        steps = [(max(0.0, k * per - 1e-9), float(v)) for k, v in enumerate(r)]
        if rep:
            steps.append((len(r) * per - 1e-9, float(r[0])))
        want, got = Reference(steps, rep), make_reference(_ref(kind, per, *args, rep), per)
        ts = np.arange(3 * len(r) + 50) * per
        ts = np.sort(np.concatenate([ts, ts + rng.uniform(-1e-3, 1e-3, ts.size) * per]))
        for t in np.maximum(ts, 0.0).tolist():
            assert got.value(t) == want.value(t), (kind, per, rep, start, dur, band, seed, t)


def test_an_excitation_of_any_length_takes_no_memory_and_its_reading_allocates_nothing(
        ) -> None:
    ref = _ref("chirp", 0.005, 0.0, 0.2, (0.5, 5.0), 1.0, 1.0, 1e9, 0)
    assert kept_bytes(lambda: make_reference(ref, 0.005), 1) < 10_000
    for kind in ("prbs", "sine", "chirp"):
        r = make_reference(_ref(kind, 0.005, 0.0, 0.2, (0.5, 5.0), 1.0, 0.0, 1e9, 0), 0.005)
        t = iter(np.arange(100_000) * 0.005)
        r.value(0.0)
        assert kept_bytes(lambda r=r, t=t: r.value(next(t)), 20_000) < 2_000, kind


def problems(text: str) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(tomllib.loads(text), "x.toml")
    return [p.describe("x.toml") for p in info.value.problems]


def test_prbs_is_two_levels_about_the_operating_point_with_bounded_holds() -> None:
    r = excitation_samples("prbs", 0.005, 0.1, 0.3, (0.5, 5.0), 1.0, 1.0, 20.0, 7)
    assert r.size == round(21.0 / 0.005)
    assert np.all(r[:200] == 0.1)
    sig = r[200:]
    np.testing.assert_allclose(np.unique(sig), [-0.2, 0.4])
    edges = np.flatnonzero(np.diff(sig) != 0)
    holds = np.diff(edges)
    bit = round(1 / (2 * 5.0 * 0.005))
    assert holds.min() >= bit and holds.max() <= bit * 10  # 1/(2 f_low) = 10 bits
    assert np.all(holds % bit == 0)
    again = excitation_samples("prbs", 0.005, 0.1, 0.3, (0.5, 5.0), 1.0, 1.0, 20.0, 7)
    other = excitation_samples("prbs", 0.005, 0.1, 0.3, (0.5, 5.0), 1.0, 1.0, 20.0, 8)
    assert np.array_equal(r, again) and not np.array_equal(r, other)


def test_sine_and_chirp_stay_within_the_amplitude() -> None:
    s = excitation_samples("sine", 0.005, 0.0, 0.5, (0.5, 5.0), 2.0, 0.0, 1.0, 0)
    assert abs(s.max() - 0.5) < 1e-3 and abs(s.min() + 0.5) < 1e-3
    assert abs(s[int(0.125 / 0.005)] - 0.5) < 1e-9  # quarter period of 2 Hz
    c = excitation_samples("chirp", 0.005, -0.5, 0.2, (0.2, 4.0), 1.0, 0.5, 10.0, 0)
    assert np.all(np.abs(c + 0.5) <= 0.2 + 1e-12)
    # the sweep: zero crossings get closer together
    z = np.flatnonzero(np.diff(np.sign(c[100:] + 0.5)) != 0)
    gaps = np.diff(z)
    assert gaps[:3].mean() > 5 * gaps[-3:].mean()


def test_the_loop_reads_the_excitation_sample_by_sample() -> None:
    cfg = with_overrides(Config(), {"reference.kind": "prbs", "reference.amplitude_v": 0.2,
                                    "reference.start_s": 0.2, "reference.duration_s": 2.0,
                                    "telemetry.enabled": False})
    s = build_session(cfg, "virtual", 2.0)
    s.run()
    r = s.stats.retained("r_v")
    want = sampled_ahead("prbs", 0.005, 0.0, 0.2, (0.5, 5.0), 1.0, 0.2, 2.0, 0)
    run = s.stats.retained("state") == 1
    k = np.flatnonzero(run)
    np.testing.assert_array_equal(r[k], want[k])
    assert s.exit_code == 0


def test_repeated_excitation_restarts() -> None:
    ref = with_overrides(Config(), {"reference.kind": "sine", "reference.frequency_hz": 1.0,
                                    "reference.start_s": 0.0, "reference.duration_s": 1.0,
                                    "reference.repeat": True}).reference
    r = make_reference(ref, 0.005)
    a = [r.value(k * 0.005) for k in range(200)]
    b = [r.value(1.0 + k * 0.005) for k in range(200)]
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_excitation_outside_the_envelope_is_a_config_error() -> None:
    p = problems('[reference]\nkind = "prbs"\noperating_point_v = 1.5\namplitude_v = 0.6\n')
    assert any("reference.amplitude_v = 0.6" in x and "operating_point_v + amplitude_v = 2.1"
               in x and "safety envelope" in x for x in p), p


def test_excitation_band_above_nyquist_and_inverted_band_are_config_errors() -> None:
    p = problems('[reference]\nkind = "chirp"\nband_hz = [1.0, 150.0]\n')
    assert any("reference.band_hz" in x and "Nyquist" in x for x in p), p
    p = problems('[reference]\nkind = "chirp"\nband_hz = [5.0, 1.0]\n')
    assert any("reference.band_hz" in x and "f_low_hz < f_high_hz" in x for x in p), p
    p = problems('[reference]\nkind = "sine"\nfrequency_hz = 100.0\n')
    assert any("reference.frequency_hz" in x for x in p), p
    p = problems('[reference]\nkind = "square"\n')
    assert any('reference.kind = "square"' in x for x in p), p


def test_an_unused_step_profile_is_not_held_against_an_excitation() -> None:
    cfg = parse_config(tomllib.loads('[reference]\nkind = "prbs"\n'
                                     'profile = [{t_s = 0.0, r_v = 5.0}]\n'), "x")
    assert cfg.reference.kind == "prbs"
    assert problems('[reference]\nprofile = [{t_s = 0.0, r_v = 5.0}]\n')


def test_setpoint_margin_narrows_the_excitation_range_when_configured() -> None:
    """``safety.setpoint_margin_v`` (another issue's key) applies once it exists."""
    from maglev_rt.config.rules import _setpoint_range

    cfg = Config()
    lo, hi, _ = _setpoint_range(cfg)
    margin = float(getattr(cfg.safety, "setpoint_margin_v", 0.0))
    assert (lo, hi) == (cfg.safety.y_min_v + margin, cfg.safety.y_max_v - margin)
