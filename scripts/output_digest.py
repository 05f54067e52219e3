#!/usr/bin/env python
"""Digests of the outputs of a fixed set of runs, to show that a change leaves them unchanged.

    python scripts/output_digest.py > before.json              # before the change
    python scripts/output_digest.py --compare before.json      # after it; exit 1 where anything differs
    python scripts/output_digest.py --fingerprint --write tests/data/output_fingerprint.json

The runs (``CASES``) take the paper scene through each layer: the reference alone on the
fixed-grid BDF2 and on OSQP, point-mass and quadrotor bodies, SAAR in the loop, and a generated
scene (its file's text included) under the joint CBF scheme.

Two kinds of digest:

* by default a SHA-256 of every trajectory array (dtype, shape and bytes) and of every summary
  value but the wall-clock timings, so two digests agree only where the outputs are the same to
  the last bit.  That holds on one machine with one set of library versions: use it before and
  after a change on the same machine.
* ``--fingerprint``: numbers (sums, extremes, end values of every array; the summary's values) of
  shorter runs, compared with a relative tolerance of ``RTOL``, so that the comparison survives
  another CPU's last bits but not a change of behaviour.  ``tests/integration/
  test_outputs_unchanged.py`` compares against the committed one; a change that means to change
  the outputs writes it again with ``--write`` and says so.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from saar_mj.generate import dumps_scene, generate_scene
from saar_mj.runner import run_scene
from saar_mj.scenario import PAPER_SCENE, load_scene, parse_scene

TIMING_KEYS = ("wall_s", "real_time_factor", "physics_wall_s", "body_filter_wall_s", "saar_mj_version", "scene_path")
RTOL = 1e-6  # fingerprints: relative to the largest magnitude of the array (or to the value)
ATOL = 1e-9  # and absolute: quantities that are rounding-level by nature (a point mass's
             # max_accel_error, about 1e-12) differ in their last bits between builds and orders of summation
FINGERPRINT_DURATION = 4.0  # s, longest run of a fingerprint (past the attack onset at 3 s)


def cases(short: bool = False):
    """(name, scene, body, duration) of every run; ``scene`` a string: a scene file's text to digest."""
    paper = load_scene(PAPER_SCENE)
    generated = generate_scene(6, 4, 3, duration=2.0)
    joint = parse_scene(generated)
    cut = (lambda d: min(d, FINGERPRINT_DURATION)) if short else (lambda d: d)
    yield "paper-pointmass", paper, "pointmass", cut(paper.duration)
    yield "paper-none-bdf2", paper.with_(integration=replace(paper.integration, method="bdf2")), "none", cut(6.0)
    yield "paper-quadrotor", paper, "quadrotor", cut(4.0)
    yield "paper-closed-pointmass", paper.with_(physics=replace(paper.physics, loop="closed")), "pointmass", cut(4.0)
    yield "paper-osqp", paper.with_(integration=replace(paper.integration, qp_solver="osqp")), "none", cut(4.0)
    yield "generated-N6-joint", joint.with_(safety=replace(joint.safety, scheme="joint")), "pointmass", 2.0
    yield "generated-N6-file", dumps_scene(generated), None, None


def _untimed(value):
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in TIMING_KEYS}
    return value


def hashes(summary: dict, trajectory: dict) -> dict[str, str]:
    out = {}
    for key in sorted(trajectory):
        a = np.ascontiguousarray(np.asarray(trajectory[key]))
        out[f"trajectory.{key}"] = hashlib.sha256(f"{a.dtype}{a.shape}".encode() + a.tobytes()).hexdigest()[:16]
    for key, value in sorted(_untimed(summary).items()):
        out[f"summary.{key}"] = hashlib.sha256(json.dumps(value, sort_keys=True, default=repr).encode()).hexdigest()[:16]
    return out


def _numbers(a: np.ndarray) -> dict:
    a = np.asarray(a)
    entry = {"shape": list(a.shape), "dtype": a.dtype.kind}
    if a.dtype.kind in "biu":
        entry["sum"] = int(a.astype(np.int64).sum())
    elif a.dtype.kind == "f":
        finite = a[np.isfinite(a)]
        last = a.reshape(len(a), -1)[-1] if a.ndim > 1 else a.reshape(-1)[-1:]
        entry.update(finite=int(finite.size), sum=float(finite.sum()), abs_sum=float(np.abs(finite).sum()),
                     max=float(finite.max(initial=-math.inf)), min=float(finite.min(initial=math.inf)),
                     last=[float(v) for v in last[:6]])
    else:
        entry["value"] = a.tolist()
    return entry


def fingerprint(summary: dict, trajectory: dict) -> dict:
    return {"trajectory": {key: _numbers(trajectory[key]) for key in sorted(trajectory)},
            "summary": json.loads(json.dumps(_untimed(summary), default=repr))}


def run_all(kind: str) -> dict:
    out = {}
    for name, scene, body, duration in cases(short=kind == "fingerprint"):
        if body is None:
            out[name] = hashlib.sha256(scene.encode()).hexdigest()[:16]
            continue
        run = run_scene(scene, body=body, duration=duration, progress=False)
        if kind == "fingerprint":
            out[name] = fingerprint(run.summary, run.trajectory)
        else:
            out.update({f"{name}.{k}": v for k, v in hashes(run.summary, run.trajectory).items()})
    return out


def _close(ref, new, scale: float) -> bool:
    if isinstance(ref, bool) or not isinstance(ref, (int, float)) or not isinstance(new, (int, float)):
        return ref == new
    if isinstance(ref, int) and isinstance(new, int):
        return ref == new
    if math.isinf(ref) or math.isinf(new):
        return ref == new
    return abs(ref - new) <= max(RTOL * max(abs(ref), scale), ATOL)


def differences(ref, new, where: str = "", scale: float = 0.0) -> list[str]:
    """Where two fingerprints (or hash digests) disagree, beyond RTOL (or ATOL) for floats."""
    if isinstance(ref, dict) and isinstance(new, dict):
        if "abs_sum" in ref and "max" in ref:  # a float array: its own magnitude sets the scale
            scale = max(abs(ref["max"]), abs(ref["min"]), ref["abs_sum"] / max(ref["finite"], 1))
        out = [f"{where}{k}: only in one" for k in sorted(set(ref) ^ set(new))]
        for k in sorted(set(ref) & set(new)):
            out += differences(ref[k], new[k], f"{where}{k}.", scale)
        return out
    if isinstance(ref, list) and isinstance(new, list):
        if len(ref) != len(new):
            return [f"{where[:-1]}: length {len(ref)} != {len(new)}"]
        return [d for i, (a, b) in enumerate(zip(ref, new)) for d in differences(a, b, f"{where}{i}.", scale)]
    return [] if _close(ref, new, scale) else [f"{where[:-1]}: {ref!r} != {new!r}"]


def dumps(digest: dict) -> str:
    """JSON with one line per array or summary value, so that a changed output is one changed line."""
    def block(d: dict, depth: int) -> str:
        pad = " " * depth
        rows = [f"{pad}{json.dumps(k)}: " + (block(v, depth + 1) if isinstance(v, dict) and depth < 3 else
                                           json.dumps(v, separators=(", ", ": ")))
                for k, v in d.items()]
        return "{\n" + ",\n".join(rows) + "\n" + " " * (depth - 1) + "}"

    return block(digest, 1) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fingerprint", action="store_true", help="numbers of shorter runs, compared within RTOL")
    p.add_argument("--compare", type=Path, default=None, help="a digest written before; report what differs")
    p.add_argument("--write", type=Path, default=None, help="write the digest to FILE (default: stdout)")
    args = p.parse_args(argv)
    d = run_all("fingerprint" if args.fingerprint else "hashes")
    if args.compare is None:
        text = dumps(d)
        if args.write:
            args.write.write_text(text)
        else:
            sys.stdout.write(text)
        return 0
    differ = differences(json.loads(args.compare.read_text()), d)
    for line in differ:
        print(f"differs: {line}")
    print("outputs unchanged" + (" bit for bit" if not args.fingerprint else f" within {RTOL:g}") if not differ
          else f"{len(differ)} differences")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
