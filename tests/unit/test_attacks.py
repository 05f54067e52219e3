import numpy as np

from saar_mj.saar.attacks import Attacks, safe_exp
from saar_mj.scenario import AttackSet


def spec(exponent, **extra):
    rng = np.random.default_rng(1)
    return AttackSet(start=3.0, exponent=exponent, a_amp=rng.normal(size=(4, 3)), a_rate=np.full((4, 3), 0.1),
                     ol_amp=rng.normal(size=(4, 3)), ol_rate=np.full((4, 3), 0.2), **extra)


def test_zero_before_start():
    att = Attacks(spec("t"))
    for t in (0.0, 1.0, 2.999999):
        ga, gol = att(t)
        assert not ga.any() and not gol.any()


def test_value_at_and_after_start():
    s = spec("t")
    ga, gol = Attacks(s)(3.0)
    np.testing.assert_allclose(ga, s.a_amp * np.exp(0.3))
    np.testing.assert_allclose(gol, s.ol_amp * np.exp(0.6))
    ga, _ = Attacks(spec("t-start"))(3.0)
    np.testing.assert_allclose(ga, s.a_amp)
    ga, _ = Attacks(spec("t-start"))(5.0)
    np.testing.assert_allclose(ga, s.a_amp * np.exp(0.2))


def test_switch_time_and_overflow_guard():
    assert Attacks(spec("t")).switch_times(0.0, 20.0) == [3.0]
    assert Attacks(spec("t")).switch_times(4.0, 20.0) == []
    with np.errstate(over="raise"):
        assert np.isfinite(safe_exp(1e6))


def test_other_kinds_and_per_follower_onsets():
    kinds = np.array([0, 1, 2, 3])
    s = spec("t", a_kind=kinds, a_omega=np.full((4, 3), 2.0), a_phase=np.zeros((4, 3)),
             a_start=np.array([3.0, 3.0, 4.0, 5.0]))
    att = Attacks(s)
    assert att.switch_times(0, 20) == [3.0, 4.0, 5.0]
    ga, _ = att(4.5)
    np.testing.assert_allclose(ga[0], s.a_amp[0] * np.exp(0.45))  # exponential in t
    np.testing.assert_allclose(ga[1], s.a_amp[1])  # constant (bounded)
    np.testing.assert_allclose(ga[2], s.a_amp[2] * np.sin(2.0 * 0.5))  # sinusoid since its own onset
    assert not ga[3].any()  # the ramp starts at 5 s
    ga, _ = att(7.0)
    np.testing.assert_allclose(ga[3], s.a_amp[3] + 0.1 * 2.0)
