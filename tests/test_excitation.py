"""Reference kinds prbs, sine, chirp: the signals, their validation, the loop reading them."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from maglev_rt.config import Config, ConfigError, parse_config, with_overrides
from maglev_rt.runtime.reference import excitation_samples, make_reference
from maglev_rt.runtime.session import build_session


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


def test_the_loop_reads_the_precomputed_excitation_sample_by_sample() -> None:
    cfg = with_overrides(Config(), {"reference.kind": "prbs", "reference.amplitude_v": 0.2,
                                    "reference.start_s": 0.2, "reference.duration_s": 2.0,
                                    "telemetry.enabled": False})
    s = build_session(cfg, "virtual", 2.0)
    s.run()
    r = s.stats.retained("r_v")
    want = excitation_samples("prbs", 0.005, 0.0, 0.2, (0.5, 5.0), 1.0, 0.2, 2.0, 0)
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
