"""False data injection attacks gamma^a_i (control-input layer) and gamma^ol_i (observer layer).

The paper's family (Section V) is component-wise exponential, ``amp * exp(rate * tau)``, switched
on at the onset; ``tau`` is ``t`` or ``t - start`` (the scene's ``attacks.exponent``).  Scenes may
also use bounded (constant), sinusoidal and ramp attacks, per follower and layer, with their own
onset (see :class:`saar_mj.scenario.AttackSet`).  Before its onset every attack is exactly zero.
"""

from __future__ import annotations

import numpy as np

from ..scenario import AttackSet

EXP_CAP = 700.0  # exp(700) ~ 1e304: larger arguments would overflow a double
EXPONENTIAL, CONSTANT, SINUSOID, RAMP = range(4)  # index into scenario.ATTACK_KINDS


def safe_exp(arg: np.ndarray | float) -> np.ndarray:
    """exp() with its argument capped below overflow; callers check the state for runaway."""
    return np.exp(np.minimum(arg, EXP_CAP))


class _Layer:
    def __init__(self, table: dict[str, np.ndarray], exponent: str):
        self.amp, self.rate, self.omega, self.phase = table["amp"], table["rate"], table["omega"], table["phase"]
        self.start = table["start"]
        self.kind = table["kind"][:, None]
        self.exp_offset = (self.start if exponent == "t-start" else np.zeros_like(self.start))[:, None]
        self.silent = not np.any(self.amp) and not np.any(self.rate * (self.kind == RAMP))

    def __call__(self, t: float, on: np.ndarray) -> np.ndarray:
        if self.silent or not on.any():
            return np.zeros_like(self.amp)
        since = t - self.start[:, None]
        value = np.where(self.kind == EXPONENTIAL, self.amp * safe_exp(self.rate * (t - self.exp_offset)),
                         np.where(self.kind == CONSTANT, self.amp,
                                  np.where(self.kind == SINUSOID, self.amp * np.sin(self.omega * since + self.phase),
                                           self.amp + self.rate * since)))
        return np.where(on[:, None], value, 0.0)


class Attacks:
    def __init__(self, spec: AttackSet):
        self.spec = spec
        self.a = _Layer(spec.layer("a"), spec.exponent)
        self.ol = _Layer(spec.layer("ol"), spec.exponent)

    def onsets(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Which followers' attacks are on at t (``t >= onset``), per layer, [N] bool each."""
        return t >= self.a.start, t >= self.ol.start

    def __call__(self, t: float, on: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(gamma^a [N, m], gamma^ol [N, n]) at time t.

        ``on`` overrides the switches: an integrator segment that ends at an onset evaluates its
        last collocation point with that attack still off.
        """
        on_a, on_ol = self.onsets(t) if on is None else on
        return self.a(t, on_a), self.ol(t, on_ol)

    def switch_times(self, t0: float, t1: float) -> list[float]:
        """Onsets inside (t0, t1), where an adaptive integrator must restart."""
        times = set()
        for layer in (self.a, self.ol):
            if not layer.silent:
                times.update(float(s) for s in layer.start if t0 < s < t1)
        return sorted(times)
