import numpy as np

from saar_mj.saar.attacks import Attacks, safe_exp
from saar_mj.scenario import AttackSet


def spec(exponent):
    rng = np.random.default_rng(1)
    return AttackSet(start=3.0, exponent=exponent, a_amp=rng.normal(size=(4, 3)), a_rate=np.full((4, 3), 0.1),
                     ol_amp=rng.normal(size=(4, 3)), ol_rate=np.full((4, 3), 0.2))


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
