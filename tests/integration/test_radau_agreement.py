"""Agreement of the fixed-grid integrators with Radau over whole runs, past the point where a
frozen CBF row once made them part from it."""

from dataclasses import replace

import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.generate import generate_scene
from saar_mj.metrics import containment_error, ec_norm, min_pair_distance, tail_max
from saar_mj.runner import resolve_scene
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, integrate
from saar_mj.scenario import parse_scene


def run(sc, duration, **integration):
    sc = sc.with_(duration=duration, integration=replace(sc.integration, **integration))
    dz = design(sc)
    return integrate(build_reference(sc, dz, ControllerOptions()), duration, 1e-3), dz


def ec_tail(r, dz):
    return tail_max(ec_norm(containment_error(r.x, r.leaders, dz.W)), r.t)


# The scenes on which a fixed-grid run once ended "completed" far from Radau (the paper scene
# with c_i = 0.03 at 20 s: tail 0.943 against 0.1095, max |u| 82.9 against 14.85): the CBF
# filter's rows were frozen per implicit step while the higher-index followers' inputs carry
# boundary-layer gains of 1e5-1e6 late in the run.
def _paper_c(c):
    sc = resolve_scene(None)
    return sc.with_(c=np.full(sc.N, c))


AGREEMENT = {
    "paper c=0.01 20 s": (lambda: _paper_c(0.01), 20.0),
    "paper c=0.03 20 s": (lambda: _paper_c(0.03), 20.0),
    "generated N=4 M=4 seed 0 36 s": (lambda: parse_scene(generate_scene(4, 4, seed=0)), 36.0),
}
CASES = [("paper c=0.01 20 s", "implicit-euler"), ("paper c=0.01 20 s", "bdf2"), ("paper c=0.03 20 s", "bdf2"),
         pytest.param("generated N=4 M=4 seed 0 36 s", "bdf2", marks=pytest.mark.slow)]


@pytest.fixture(scope="module")
def radau_of():
    cache = {}

    def get(case):
        if case not in cache:
            make, T = AGREEMENT[case]
            cache[case] = run(make(), T, method="Radau", rtol=1e-6, atol=1e-8, max_step=0.05)
        return cache[case]
    return get


@pytest.mark.parametrize("case, method", CASES)
def test_agrees_with_radau_and_with_its_companion(case, method, radau_of):
    """At the generated scenes' setting (step 1e-3, step_tol 3e-4) and checked by its companion run,
    each fixed-grid run completes and agrees with Radau: the tail bound of ||e_c|| within 2 %, the
    minimum distance within 1 mm.  (Left out, their two runs taking minutes to tens of minutes: the
    runs that their companions flag, implicit-euler on the paper scene with c_i = 0.03 and both
    methods on it at 36 s, and implicit-euler on the generated scene, which agrees; see the README's
    table.)"""
    radau, dz = radau_of(case)
    make, T = AGREEMENT[case]
    r, _ = run(make(), T, method=method, step=1e-3, step_tol=3e-4, companion=True)
    assert radau.status == "completed"
    assert r.status == "completed", r.stop_reason  # measured: each case agrees with its companion
    assert abs(ec_tail(r, dz) - ec_tail(radau, dz)) <= 0.02 * ec_tail(radau, dz)
    assert abs(min_pair_distance(r.x) - min_pair_distance(radau.x)) <= 1e-3
