"""Where the quadrotor certificate's prediction error comes from, measured with MuJoCo as the truth.

For the scene of a case (``paper:SECONDS``, ``closed`` is not supported, ``N<k>[+hover|+safe]:SECONDS`` as in
``certificate_check.py``), quadrotors, certificate on: every EVERY-th control period k the MuJoCo state is copied
before the period, and the copy is run forward for one lag with the command the prediction holds (the last one
issued before k) applied to every body.  Then, per body, one lag ahead,

* model error: ``||p_hold - p^||``, what MuJoCo does with the held command against the certificate's prediction;
* window error: ``||p - p_hold||``, what the commands issued inside the window did (p: the run's own position);
* total: ``||p - p^||`` (``body_filter_prediction_error`` is its largest value over every period).

Usage: python scripts/prediction_error.py [CASE] [EVERY]   (default paper:20, 10)"""

from __future__ import annotations

import sys

import mujoco
import numpy as np

from saar_mj.sim.physics import BodyLoop
from saar_mj.sim.tracking import filtered_acceleration, make_tracker

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from certificate_check import scene  # noqa: E402


def rollout(loop: BodyLoop, tracker, scratch: mujoco.MjData, c: np.ndarray, M: int) -> np.ndarray:
    """Positions [N, 3] after M control periods of ``scratch`` (a copy of the state at the start of a period,
    after ``mj_step1``) with the commands ``c`` [N, 3] held by every body's tracking law."""
    model, zero, rows = loop.model, np.zeros_like(c), np.ones(len(c), dtype=bool)
    for m in range(M):
        if m > 0:
            mujoco.mj_step1(model, scratch)
        tracker.command(scratch, zero, zero, zero)  # reads the attitude and rates the law needs
        tracker.apply(scratch, c, rows)
        mujoco.mj_step2(model, scratch)
        for _ in range(loop.substeps - 1):
            mujoco.mj_step1(model, scratch)
            mujoco.mj_step2(model, scratch)
    mujoco.mj_step1(model, scratch)
    return scratch.qpos[loop.pos_idx].copy()


def main(case: str, every: int) -> None:
    from saar_mj.runner import run_scene

    sc = scene(case)
    res = run_scene(sc, body="quadrotor", body_filter=True, progress=False)
    ref = res.reference
    T = len(ref.t)
    loop = BodyLoop(sc, "quadrotor", T, None, True)
    cert, M = loop.cert, loop.cert.M
    twin = make_tracker(loop.scene)  # a second tracking law for the copies (no noise: the state is exact)
    scratch = mujoco.MjData(loop.model)
    x_ref = sc.origin + ref.x
    a_ref = filtered_acceleration(ref.v, sc.physics.control_period, loop.tracker.accel_tau)
    loop.place(x_ref[0], ref.v[0], a_ref[0])
    leaders = sc.origin + ref.leaders
    starts, held, predicted = [], [], []
    hold = {}  # period -> positions one lag ahead with the held command
    for k in range(T):
        loop.sense(k, leaders[k])
        if k == T - 1:
            break
        sample = k % every == 0 and k + M < T
        if sample:
            mujoco.mj_copyData(scratch, loop.model, loop.data)
            c = cert.pending[(cert._head[0] + M - 1) % M].copy()
        loop.act(x_ref[k], ref.v[k], a_ref[k])
        if sample:
            starts.append(k)
            predicted.append(cert._p.copy())
            hold[k] = rollout(loop, twin, scratch, c, M)
    run = loop.result(ref.t, x_ref, "completed")
    ks = np.array(starts)
    p_hat = np.array(predicted)
    p_hold = np.array([hold[k] for k in starts])
    p_true = run.body_pos[ks + M]
    parts = {"model": p_hold - p_hat, "window": p_true - p_hold, "total": p_true - p_hat}
    print(f"{case}: {len(ks)} periods (every {every}), lag {M} periods; e_lag = {cert.bounds.lag_error:.4f} m; "
          f"body_filter_prediction_error of the run {run.body_filter_prediction_error:.4f} m, condition held: "
          f"{run.body_filter_condition_held}")
    for name, d in parts.items():
        n = np.linalg.norm(d, axis=2)
        t, i = np.unravel_index(int(n.argmax()), n.shape)
        hz = np.linalg.norm(d[..., :2], axis=2)
        print(f"  {name:6s}: max {n.max():.4f} m (at t = {ks[t] * sc.physics.control_period:.3f} s, follower {i + 1}: "
              f"horizontal {hz[t, i]:.4f}, vertical {d[t, i, 2]:+.4f}); 99th percentile {np.percentile(n, 99):.4f}, "
              f"median {np.median(n):.4f}; largest horizontal {hz.max():.4f}, vertical {np.abs(d[..., 2]).max():.4f}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "paper:20", int(sys.argv[2]) if len(sys.argv) > 2 else 10)
