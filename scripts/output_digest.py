#!/usr/bin/env python
"""Fingerprint one run's outputs, to check that a change leaves them unchanged bit for bit.

    python scripts/output_digest.py > digest.json              # before the change
    python scripts/output_digest.py --compare digest.json      # after it; exit 1 where anything differs

The digest holds a SHA-256 of every trajectory array (its dtype, shape and bytes) and of every
summary value except the wall-clock timings, so two runs compare equal only where their outputs
are the same to the last bit.  Bit-for-bit equality holds on one machine and one set of library
versions; across machines compare with tests/integration/test_outputs_unchanged.py instead.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys

from dataclasses import replace

import numpy as np

from saar_mj.generate import dumps_scene, generate_scene
from saar_mj.runner import run_scene
from saar_mj.scenario import PAPER_SCENE, load_scene, parse_scene

TIMING_KEYS = ("wall_s", "real_time_factor", "physics_wall_s", "body_filter_wall_s", "saar_mj_version")


def _untimed(value):
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in TIMING_KEYS}
    return value


def digest(summary: dict, trajectory: dict) -> dict[str, str]:
    out = {}
    for key in sorted(trajectory):
        a = np.ascontiguousarray(np.asarray(trajectory[key]))
        out[f"trajectory.{key}"] = hashlib.sha256(f"{a.dtype}{a.shape}".encode() + a.tobytes()).hexdigest()[:16]
    for key, value in sorted(_untimed(summary).items()):
        out[f"summary.{key}"] = hashlib.sha256(json.dumps(value, sort_keys=True, default=repr).encode()).hexdigest()[:16]
    return out


def _cases():
    """(name, scene, body, duration): the paper scene through each layer and integrator, and a
    generated scene (its file's text included, so scene generation is covered too)."""
    paper = load_scene(PAPER_SCENE)
    generated = generate_scene(6, 4, 3, duration=2.0)
    yield "paper-pointmass", paper, "pointmass", None
    yield "paper-none-bdf2", paper.with_(integration=replace(paper.integration, method="bdf2")), "none", 6.0
    yield "paper-quadrotor", paper, "quadrotor", 4.0
    yield "paper-closed-pointmass", paper.with_(physics=replace(paper.physics, loop="closed")), "pointmass", 4.0
    yield "paper-osqp", paper.with_(integration=replace(paper.integration, qp_solver="osqp")), "none", 4.0
    yield "generated-N6-joint", parse_scene(generated).with_(safety=replace(parse_scene(generated).safety,
                                                                              scheme="joint")), "pointmass", None
    yield "generated-N6-file", dumps_scene(generated), None, None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--compare", default=None, help="a digest written before; report what differs")
    args = p.parse_args(argv)
    d = {}
    for name, scene, body, duration in _cases():
        if body is None:
            d[f"{name}"] = hashlib.sha256(scene.encode()).hexdigest()[:16]
            continue
        run = run_scene(scene, body=body, duration=duration, progress=False)
        d.update({f"{name}.{k}": v for k, v in digest(run.summary, run.trajectory).items()})
    if args.compare is None:
        json.dump(d, sys.stdout, indent=1)
        print()
        return 0
    with open(args.compare) as fh:
        ref = json.load(fh)
    differ = sorted(k for k in set(ref) | set(d) if ref.get(k) != d.get(k))
    for k in differ:
        print(f"differs: {k}")
    print(f"{len(d) - len(differ)} of {len(set(ref) | set(d))} outputs equal bit for bit")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
