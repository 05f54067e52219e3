"""The benchmark's default cases, apart from the benchmark so that the command line can list them
without loading what the benchmark runs.

A case is ``reference`` (the reference layer alone), ``pointmass`` or ``quadrotor`` (the paper
scene on that body; ``+off`` with the body certificate off, ``+rerun``/``+video`` with that
recorder), or ``N<k>[@<s>][+nb][+joint][+quadrotor]`` (k generated followers, targets s d_s apart,
the neighbourhood filter, the joint QP, quadrotor bodies); :mod:`saar_mj.bench` reads them.
"""

DEFAULT_CASES = ("reference", "pointmass", "pointmass+off", "quadrotor", "quadrotor+off", "pointmass+rerun",
                 "pointmass+video", "N10", "N30", "N100+nb")
