"""Quadrotor body certificate, both ways: contacts with the filter on and off on the paper scene
(reference loop and SAAR in the loop) and on generated scenes, with the filter's share of the
wall time.  Usage: python scripts/certificate_check.py [CASE ...] where CASE is
``paper:SECONDS``, ``closed:SECONDS`` or ``N<k>:SECONDS``, each with ``+hover`` for bodies that start at
rest (``physics.start = "hover"``; default: the set below)."""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from saar_mj.bench import _scene_for
from saar_mj.runner import resolve_scene, run_scene

DEFAULT = ["paper:6", "closed:1.2", "N30:2", "N100+hover:2"]
KEYS = ["status", "simulated_s", "contacts_pairs", "contacts_floor", "min_pair_distance_body", "body_filter_backup_steps",
        "body_filter_active_s", "body_filter_start_outside", "max_accel_error", "body_filter_prediction_error"]


def scene(case: str):
    name, seconds = case.split(":")
    name, hover = name.removesuffix("+hover"), name.endswith("+hover")
    if name in ("paper", "closed"):
        sc = resolve_scene(None)
        if name == "closed":
            sc = sc.with_(physics=replace(sc.physics, loop="closed"))
    else:
        sc = _scene_for(name, None)
    if hover:
        sc = sc.with_(physics=replace(sc.physics, start="hover"))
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
            vals = " ".join(f"{k}={s.get(k)!s:.8}" for k in KEYS if k in s)
            print(f"{case} filter {'on ' if on else 'off'}: wall {wall:.2f} s physics {s.get('physics_wall_s', 0):.2f} s "
                  f"filter {s.get('body_filter_wall_s', 0):.2f} s | {vals}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:] or DEFAULT)
