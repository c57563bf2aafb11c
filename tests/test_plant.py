"""Plant physics: eq. (4), (5), (18), and the linearisation against the nonlinear model."""

import numpy as np
import pytest
import scipy.linalg

from maglev_rt.control import plant as pl

P = pl.PlantParams()


def test_eq18_ad_reproduced_to_4_decimals() -> None:
    m = pl.prediction_model(P, 0.0, 0.005, "derived")
    np.testing.assert_array_equal(np.round(m.ad, 4), pl.PAPER_AD)


def test_printed_bd_is_the_one_of_m_0_021_kg() -> None:
    derived = pl.prediction_model(P, 0.0, 0.005, "derived")
    np.testing.assert_allclose(derived.bd.ravel(), [-0.01410, -5.65102], atol=1e-5)
    p21 = pl.PlantParams(m_kg=0.0210)
    bd21 = pl.prediction_model(p21, 0.0, 0.005, "derived").bd
    np.testing.assert_array_equal(np.round(bd21, 4), pl.PAPER_BD)


def test_zoh_matches_scipy_expm_for_other_points_and_periods() -> None:
    for y_bar in (-1.0, 0.0, 0.7):
        a_c, b_c = pl.linearise(P, y_bar)
        for t in (0.001, 0.005, 0.02):
            ad, bd = pl.discretise_zoh(a_c, b_c, t)
            big = np.zeros((3, 3))
            big[:2, :2], big[:2, 2:] = a_c, b_c
            e = scipy.linalg.expm(big * t)
            np.testing.assert_allclose(ad, e[:2, :2], rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(bd, e[:2, 2:], rtol=1e-12, atol=1e-14)


def test_equilibrium_input_holds_the_sphere() -> None:
    for y_bar in (-1.5, 0.0, 1.2):
        u_bar = pl.equilibrium_u_v(P, y_bar)
        assert abs(pl.accel_v_per_s2(P, y_bar, u_bar)) < 1e-9
    assert pl.equilibrium_u_v(P, 0.0) == pytest.approx(2.6122066, abs=1e-6)


def test_linearisation_matches_finite_differences() -> None:
    for y_bar in (-1.0, 0.0, 1.0):
        u_bar = pl.equilibrium_u_v(P, y_bar)
        a_c, b_c = pl.linearise(P, y_bar)
        h = 1e-6
        dfdy = (pl.accel_v_per_s2(P, y_bar + h, u_bar) - pl.accel_v_per_s2(P, y_bar - h, u_bar)) / (2 * h)
        dfdu = (pl.accel_v_per_s2(P, y_bar, u_bar + h) - pl.accel_v_per_s2(P, y_bar, u_bar - h)) / (2 * h)
        assert a_c[1, 0] == pytest.approx(dfdy, rel=1e-6)
        assert b_c[1, 0] == pytest.approx(dfdu, rel=1e-6)
        assert a_c[0, 1] == 1.0 and a_c[0, 0] == 0.0 and a_c[1, 1] == 0.0
        assert np.all(np.linalg.eigvals(a_c).real.max() > 0)  # open-loop unstable


def test_paper_model_refuses_other_operating_points() -> None:
    with pytest.raises(ValueError, match="derived"):
        pl.prediction_model(P, 0.5, 0.005, "paper")
    with pytest.raises(ValueError, match="derived"):
        pl.prediction_model(P, 0.0, 0.001, "paper")
    with pytest.raises(ValueError, match="expected one of"):
        pl.prediction_model(P, 0.0, 0.005, "exact")


def test_vectorised_acceleration_is_eq3() -> None:
    """identify simulates with accel_v_per_s2 on arrays: eq. (3) written out, element by
    element (including the driver's zero-current floor), and the same for floats."""
    import numpy as np

    from maglev_rt.control.plant import PlantParams, accel_v_per_s2

    p = PlantParams().scaled_k(0.9)
    y = np.linspace(-2.0, 2.0, 7)
    u = np.linspace(-4.0, 5.0, 7)  # -4 V: below "no current"
    got = accel_v_per_s2(p, y, u)
    want = [p.gamma_v_per_m * p.g_m_per_s2 - p.k_n_m2_per_a2 * max(p.rho_i_a_per_v * b + p.i0_a,
            0.0) ** 2 * p.gamma_v_per_m**3 / (p.m_kg * (a - p.y0_v) ** 2)
            for a, b in zip(y.tolist(), u.tolist(), strict=True)]
    np.testing.assert_allclose(got, want, rtol=1e-14)
    assert [float(accel_v_per_s2(p, a, b)) for a, b in zip(y.tolist(), u.tolist(),
                                                            strict=True)] == got.tolist()
