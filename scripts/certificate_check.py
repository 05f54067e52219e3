"""Quadrotor body certificate, both ways: contacts with the filter on and off on the paper scene
(reference loop and SAAR in the loop) and on generated scenes, with the filter's share of the
wall time.  Usage: python scripts/certificate_check.py [CASE ...] where CASE is
``paper:SECONDS``, ``closed:SECONDS`` or ``N<k>:SECONDS``, each with ``+hover`` for bodies that start at
rest (``physics.start = "hover"``, the generated scenes' own start), ``+safe`` for bodies that start as fast
along the reference as the certificate's safe set allows (``physics.start = "safe"``) or ``+reference`` for
bodies on the reference's own velocity (default: the set below)."""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from saar_mj.bench import _scene_for
from saar_mj.runner import resolve_scene, run_scene
from saar_mj.sim.certificate import body_bounds
from saar_mj.sim.physics import safe_start_factor
from saar_mj.sim.scene import build_model
from saar_mj.sim.tracking import make_tracker

DEFAULT = ["paper:6", "closed:1.2", "N30:2", "N100+safe:2"]
KEYS = ["status", "simulated_s", "contacts_pairs", "contacts_floor", "min_pair_distance_body", "body_filter_backup_steps",
        "body_filter_active_s", "body_filter_start_outside", "max_accel_error", "body_filter_prediction_error",
        "body_filter_lag_error", "body_filter_condition_held"]


def scene(case: str):
    name, seconds = case.split(":")
    start = next((s for s in ("hover", "safe", "reference") if name.endswith("+" + s)), None)
    name = name.removesuffix(f"+{start}")
    if name in ("paper", "closed"):
        sc = resolve_scene(None)
        if name == "closed":
            sc = sc.with_(physics=replace(sc.physics, loop="closed"))
    else:
        sc = _scene_for(name, None)
    if start is not None:
        sc = sc.with_(physics=replace(sc.physics, start=start))
    return sc.with_(duration=float(seconds))


def main(cases: list[str]) -> None:
    body = "quadrotor"
    for case in cases:
        sc = scene(case)
        row = {}
        for on in (True, False):
            t0 = time.perf_counter()
            res = run_scene(sc, body=body, body_filter=on, progress=False)
            wall = time.perf_counter() - t0
            s = res.summary
            row[on] = s
            if on and sc.physics.start == "safe":  # the factor the runs started with
                bounds = body_bounds(make_tracker(build_model(sc, body)), sc.physics.control_period)
                ref = res.reference
                lam = safe_start_factor(bounds, sc.d_s, sc.origin + ref.x[0, :, :3], ref.v[0, :, :3])
                print(f"{case}: safe start factor {lam:.3f} of the reference's initial velocity "
                      f"(up to {abs(ref.v[0]).max():.1f} m/s per axis)", flush=True)
            vals = " ".join(f"{k}={s.get(k)!s:.8}" for k in KEYS if k in s)
            print(f"{case} filter {'on ' if on else 'off'}: wall {wall:.2f} s physics {s.get('physics_wall_s', 0):.2f} s "
                  f"filter {s.get('body_filter_wall_s', 0):.2f} s | {vals}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:] or DEFAULT)
