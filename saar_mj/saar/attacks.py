"""False data injection attacks gamma^a_i (control-input layer) and gamma^ol_i (observer layer).

The paper's family (Section V) is component-wise exponential, ``amp * exp(rate * tau)``, switched
on at ``start``; ``tau`` is ``t`` or ``t - start`` (the scene's ``attacks.exponent``).  Before the
start every attack is exactly zero.
"""

from __future__ import annotations

import numpy as np

from ..scenario import AttackSet

EXP_CAP = 700.0  # exp(700) ~ 1e304: larger arguments would overflow a double


def safe_exp(arg: np.ndarray | float) -> np.ndarray:
    """exp() with its argument capped below overflow; callers check the state for runaway."""
    return np.exp(np.minimum(arg, EXP_CAP))


class Attacks:
    def __init__(self, spec: AttackSet):
        self.spec = spec
        self.offset = spec.start if spec.exponent == "t-start" else 0.0

    def active(self, t: float) -> bool:
        return t >= self.spec.start

    def __call__(self, t: float, on: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(gamma^a [N, m], gamma^ol [N, n]) at time t.

        ``on`` overrides the switch (``t >= start``): an integrator segment that ends at the onset
        evaluates its last collocation point with the attacks still off.
        """
        s = self.spec
        if not (t >= s.start if on is None else on):
            return np.zeros_like(s.a_amp), np.zeros_like(s.ol_amp)
        tau = t - self.offset
        return s.a_amp * safe_exp(s.a_rate * tau), s.ol_amp * safe_exp(s.ol_rate * tau)

    def switch_times(self, t0: float, t1: float) -> list[float]:
        """Discontinuities inside (t0, t1) where an adaptive integrator must restart."""
        return [self.spec.start] if t0 < self.spec.start < t1 and np.any(self.spec.a_amp != 0) | np.any(
            self.spec.ol_amp != 0) else []
