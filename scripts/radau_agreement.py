"""Whole-run agreement of the fixed-grid integrators with Radau (reference layer, no bodies).

Prints one row per (case, method): status, the tail bound of ||e_c||, the minimum pair distance,
the largest input norm, the fixed-grid counters, the wall time of the integration (in-process) and
the machine's load average (one minute) when the row was done.
A fixed-grid row that says "completed" should have its tail within 2 % of Radau's and its minimum
distance within 1 mm ("agrees" column).  The fixed-grid runs keep the scene's integration.companion
(on) unless --companion on or off says otherwise; where a companion ran, its tail bound, minimum
distance and steps are shown, its closed-loop evaluations follow the run's, and its time is part of
the wall time.  Long: several minutes per fixed-grid run on two cores.

    python scripts/radau_agreement.py [--cases NAME,...] [--methods bdf2,implicit-euler] [--step-tol 3e-4]
                                      [--companion default|on|off]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np

from saar_mj.design import design
from saar_mj.generate import generate_scene
from saar_mj.metrics import containment_error, ec_norm, min_pair_distance, tail_max
from saar_mj.runner import resolve_scene
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, integrate
from saar_mj.scenario import parse_scene


def paper(c):
    sc = resolve_scene(None)
    return sc.with_(c=np.full(sc.N, c))


CASES = {
    "paper-c0.01-20s": (lambda: paper(0.01), 20.0),
    "paper-c0.03-20s": (lambda: paper(0.03), 20.0),
    "paper-c0.01-36s": (lambda: paper(0.01), 36.0),
    "generated-N4-M4-s0-36s": (lambda: parse_scene(generate_scene(4, 4, seed=0)), 36.0),
}


def measure(sc, T, **integration):
    # no wall-time limit: on a shared machine a long run must not end on the clock
    sc = sc.with_(duration=T, integration=replace(sc.integration, wall_timeout=1e9, **integration))
    dz = design(sc)
    t0 = time.perf_counter()
    r = integrate(build_reference(sc, dz, ControllerOptions()), T, 1e-3)
    wall = time.perf_counter() - t0
    tail = tail_max(ec_norm(containment_error(r.x, r.leaders, dz.W)), r.t)
    twin = r.companion or {}
    return dict(status=r.status, tail=tail, dmin=min_pair_distance(r.x), umax=float(np.linalg.norm(r.u, axis=-1).max()),
                rejected=r.rejected_steps, at_min=r.steps_at_min, qp_switch=r.qp_switch_steps,
                newton_unresolved=r.newton_unresolved, wall=wall, steps=r.n_steps,
                rhs=f"{r.n_rhs}" + (f" + {twin['rhs_evaluations']}" if "rhs_evaluations" in twin else ""),
                companion=(f"{twin['ec_norm_tail_max']:.4f} / {twin['min_pair_distance']:.5f} / {twin['steps']}"
                           if "ec_norm_tail_max" in twin else twin.get("status", "-")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--methods", default="bdf2,implicit-euler")
    ap.add_argument("--step-tol", type=float, default=3e-4)
    ap.add_argument("--companion", choices=("default", "on", "off"), default="default",
                    help="integration.companion of the fixed-grid runs (default: the scene's)")
    args = ap.parse_args()
    companion = {} if args.companion == "default" else {"companion": args.companion == "on"}
    print("| case | method | status | tail | min distance (m) | max input | steps | rejected | at min | QP switch "
          "| Newton unresolved | companion tail / distance / steps | closed-loop evaluations (run + companion) "
          "| agrees | wall (s) | load |")
    print("| --- " * 16 + "|")
    for name in args.cases.split(","):
        make, T = CASES[name]
        ref = measure(make(), T, method="Radau", rtol=1e-6, atol=1e-8, max_step=0.05)
        row(name, "Radau 1e-6", ref, ref)
        for method in args.methods.split(","):
            row(name, f"{method} {args.step_tol:g}", measure(make(), T, method=method, step=1e-3,
                                                              step_tol=args.step_tol, **companion), ref)


def row(name, label, m, ref):
    """One table row, printed as soon as its run is done, with the load average (1 min) at its end."""
    agrees = abs(m["tail"] - ref["tail"]) <= 0.02 * ref["tail"] and abs(m["dmin"] - ref["dmin"]) <= 1e-3
    print(f"| {name} | {label} | {m['status']} | {m['tail']:.4f} | {m['dmin']:.5f} | {m['umax']:.2f} | "
          f"{m['steps']} | {m['rejected']} | {m['at_min']} | {m['qp_switch']} | {m['newton_unresolved']} | "
          f"{m['companion']} | {m['rhs']} | {'yes' if agrees else 'NO'} | {m['wall']:.1f} | {os.getloadavg()[0]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
