#!/usr/bin/env python
"""SAAR in the loop on the paper scene: how the control period T changes what the paper promises.

For each body and each control period T the paper scene runs three times: the reference loop
(the SAAR reference integrated by the scene's solver, the bodies following it) and SAAR in the
loop (``physics.loop = "closed"``) with the body certificate on and off.  The physics step is
0.25 ms in every run, so only T changes.  Printed per run: the tail maximum of ||e_c|| computed
on the body positions, the smallest body-centre distance, the physics steps with a shell contact,
the largest rhohat_i and ||u_i||, and the largest distance of a body from the same body in the
reference-loop run at the same T.  Then the change of each closed-loop figure as T is halved
(1 -> 0.5 -> 0.25 ms).

CPU-heavy (about 30 runs of 20 s simulated): run it niced,
``nice .venv/bin/python scripts/closed_loop_study.py [--bodies pointmass,quadrotor]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import replace

import numpy as np

from saar_mj.metrics import containment_error, ec_norm, tail_max
from saar_mj.runner import run_scene
from saar_mj.scenario import PAPER_SCENE, PhysicsSettings, load_scene

PERIODS_MS = (0.25, 0.5, 1.0, 2.0, 5.0)
TIMESTEP = 0.00025  # s, the physics step of every run (divides every period above)
OUTPUT_RATE = 100.0  # Hz, trajectory samples (the summary figures use every control period)
HAS_CERTIFICATE = "body_filter" in {f.name for f in dataclasses.fields(PhysicsSettings)}


def _scene(T: float, loop: str, certificate: bool | None, duration: float | None):
    sc = load_scene(PAPER_SCENE)
    if duration is not None:
        sc = sc.with_(duration=duration)
    physics = dict(timestep=TIMESTEP, control_period=T, loop=loop)
    if HAS_CERTIFICATE and certificate is not None:
        physics["body_filter"] = certificate
    return sc.with_(physics=replace(sc.physics, **physics),
                    integration=replace(sc.integration, output_rate=OUTPUT_RATE))


def _figures(result, reference=None) -> dict:
    s, traj = result.summary, result.trajectory
    x_body = traj["body_pos"] - traj["origin"]
    ec_body = tail_max(ec_norm(containment_error(x_body, traj["leaders"], result.design.W)), traj["t"])
    row = {"status": s["status"], "ec_body": ec_body, "dmin": s["min_pair_distance_body"],
           "contacts": s["contacts_pairs"], "rho": s["max_rhohat"], "u": s["max_input_norm"],
           "cert_s": s.get("body_filter_active_s"), "wall": s["wall_s"], "gap": None}
    if reference is not None:
        k = min(len(traj["t"]), len(reference.trajectory["t"]))
        row["gap"] = float(np.linalg.norm(traj["body_pos"][:k] - reference.trajectory["body_pos"][:k], axis=-1).max())
    return row


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bodies", default="pointmass,quadrotor")
    p.add_argument("--periods", default=",".join(f"{T:g}" for T in PERIODS_MS), help="control periods, ms")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scene's, 20)")
    a = p.parse_args(argv)
    periods = [float(v) / 1000.0 for v in a.periods.split(",")]
    certificates = (True, False) if HAS_CERTIFICATE else (None,)
    print(f"# SAAR in the loop, paper scene, physics step {TIMESTEP * 1e3:g} ms; "
          + ("body certificate on and off" if HAS_CERTIFICATE else "no body certificate in this build"), flush=True)
    header = (f"{'body':<10} {'T ms':>5} {'loop':<9} {'cert':>4} {'status':<10} {'tail|e_c| body':>14} "
              f"{'min d m':>8} {'contacts':>8} {'max rho':>8} {'max|u|':>8} {'cert s':>7} {'gap m':>7} {'wall s':>7}")
    for body in a.bodies.split(","):
        print("\n" + header, flush=True)
        closed: dict = {}
        for T in periods:
            t0 = time.perf_counter()
            ref = run_scene(_scene(T, "reference", True if HAS_CERTIFICATE else None, a.duration), body=body,
                            progress=False)
            rows = [("reference", certificates[0], _figures(ref))]
            for cert in certificates:
                res = run_scene(_scene(T, "closed", cert, a.duration), body=body, progress=False)
                rows.append(("closed", cert, _figures(res, ref)))
                closed[(T, cert)] = rows[-1][2]
            for loop, cert, r in rows:
                print(f"{body:<10} {T * 1e3:5g} {loop:<9} {('-' if cert is None else 'on' if cert else 'off'):>4} "
                      f"{r['status']:<10} {r['ec_body']:14.4f} {r['dmin']:8.4f} {r['contacts']:8d} {r['rho']:8.3f} "
                      f"{r['u']:8.3g} {_fmt(r['cert_s'], '.2f'):>7} {_fmt(r['gap'], '.3f'):>7} {r['wall']:7.1f}",
                      flush=True)
            print(f"{'':<10} ({time.perf_counter() - t0:.0f} s for T = {T * 1e3:g} ms)", file=sys.stderr, flush=True)
        halvings = [T for T in (0.001, 0.0005, 0.00025) if T in periods]
        for cert in certificates:
            if len(halvings) < 2:
                break
            label = "" if cert is None else f", certificate {'on' if cert else 'off'}"
            print(f"convergence, {body}{label}: " + "; ".join(
                f"T {T1 * 1e3:g} -> {T2 * 1e3:g} ms: d tail|e_c| {closed[(T2, cert)]['ec_body'] - closed[(T1, cert)]['ec_body']:+.2e}, "
                f"d min d {closed[(T2, cert)]['dmin'] - closed[(T1, cert)]['dmin']:+.2e}, "
                f"d max rho {closed[(T2, cert)]['rho'] - closed[(T1, cert)]['rho']:+.2e}"
                for T1, T2 in zip(halvings[:-1], halvings[1:])), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
