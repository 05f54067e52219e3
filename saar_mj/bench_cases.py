"""The benchmark's default cases, apart from the benchmark so that the command line can list them
without loading what the benchmark runs.

A case is ``reference`` (the reference layer alone), ``pointmass`` or ``quadrotor`` (the paper
scene on that body; ``+off`` with the body certificate off, ``+rerun``/``+video`` with that
recorder), or ``N<k>[@<s>][+nb][+joint][+quadrotor]`` (k generated followers, targets s d_s apart,
the neighbourhood filter, the joint QP, quadrotor bodies); ``+closed`` runs SAAR in the loop;
:mod:`saar_mj.bench` reads them.
"""

import re

_SUFFIXES = "off|rerun|video|closed"
CASE = re.compile(rf"(reference|pointmass|quadrotor)(\+({_SUFFIXES}))*"
                  rf"|N[1-9][0-9]*(@[0-9]+(\.[0-9]+)?)?(\+(nb|joint|quadrotor|{_SUFFIXES}))*")

DEFAULT_CASES = ("reference", "pointmass", "pointmass+off", "quadrotor", "quadrotor+off", "pointmass+rerun",
                 "pointmass+video", "N10", "N30", "N100+nb")


def check_cases(text: str) -> list[str]:
    """The comma-separated cases of ``text``; a ValueError names the first that is not a case."""
    cases = [c for c in text.split(",") if c]
    for case in cases:
        if not CASE.fullmatch(case):
            raise ValueError(f"not a bench case: {case!r} (reference, pointmass or quadrotor with +off, +rerun, "
                             "+video or +closed; or N<k>[@<s>] with +nb, +joint, +quadrotor and those)")
    if not cases:
        raise ValueError(f"no bench case in {text!r}")
    return cases
