"""Generated scenes: ``saar-mj scene generate --followers N --leaders M --seed S [--out FILE]``.

:func:`generate_scene` returns a TOML-shaped dict that :func:`saar_mj.scenario.parse_scene`
accepts; :func:`write_scene` writes it (atomically, never over an existing file unless forced).
The same (N, M, seed, options) give the same dict and the same file, byte for byte.  The TOML
text comes from a small writer with inline arrays (:mod:`saar_mj.scenario.writer`; readable at
N = 100, no tomli-w needed at run time), checked by reading it back with tomllib.  The hull
geometry lives in :mod:`saar_mj.leader_hull`.

What is drawn and what is designed
----------------------------------
Drawn (``numpy.random.default_rng``, one independent stream each for the followers' dynamics,
the attacks, the digraph and the layout, all spawned from ``seed``), around the paper's families:

* ``A_i``: diagonal uniform in [-3, -0.5], each off-diagonal entry non-zero with probability 1/2,
  of magnitude uniform in [0, 1] (negative with probability 1/4), rounded to 0.01; redrawn until
  Hurwitz with a stability margin (max Re lambda <= -0.1).
* ``B_i``: the identity (probability 1/2), the paper's mixing block ``[[a, b], [b, a]]`` on a
  random pair of axes with a, b in [0.5, 1] (``B_2`` of the paper is a = 0.5, b = 1; probability
  1/4), or a near-identity ``I + E`` with entries of E in [-0.3, 0.3] (probability 1/4); redrawn
  until its condition number is at most ``cond_max`` (10).  B_i is square and invertible, so
  (A_i, B_i) is controllable and S = A_i + B_i Pi_i has the solution Pi_i = B_i^-1 (S - A_i).
* ``Q_i = 3 I``, ``U_i = I``, ``q_i = 10 min(1, (1.2124 / R)^2)`` (the paper's 10 on the paper's
  hull radius, scaled so that the observer adapts at the same pace on larger hulls), ``alpha_i = 1``, ``c_i = 0.01``, ``delta = 5``,
  ``c0 = 5`` and ``S`` as in the paper scene (S is skew-symmetric: the leaders rotate rigidly
  about the origin).
* Attacks of the paper's family ``amp e^(rate t)`` from t = 3 s (``exponent = "t"``): |amp|
  uniform in [1, 12] on the control-input layer and [1, 5.5] on the observer layer (random
  signs, rounded to 0.1), rates uniform in [0.04, 0.17] (rounded to 0.01).

Designed (the containment targets are fixed by construction, not sampled):

1. **Leaders.** A fixed unit configuration centred on the origin (centroid 0, farthest vertex at
   1): one point (M = 1), a segment (2), an equilateral triangle (3), the paper's regular
   tetrahedron (4), a Fibonacci sphere with its centroid removed (M >= 5); it is scaled by the
   leader radius R.  The hull is centred on the origin, so S keeps it centred.
2. **Target points.** A cubic lattice of spacing ``s = spacing_factor * d_s`` (default
   2.2 d_s), randomly rotated and offset, in the affine hull of the leaders (a line, a plane or
   space, k = 1, 2, 3 dimensions).  The candidates are the lattice points lying at least
   ``s / 2`` inside the hull; follower i gets the i-th deepest candidate ``p_i``.  R is the
   smallest radius (grown in steps of 2 %) that holds N candidates, starting from the ball
   estimate: N lattice points of spacing s fill a k-ball of radius ``s (N / omega_k)^(1/k)``
   (omega_k the volume of the unit k-ball), and the hull of radius R contains a ball of radius
   ``r_in R`` (``r_in`` the inradius of the unit configuration, 1/3 for the tetrahedron).
3. **Follower subgraph.** A random directed tree: follower i >= 2 receives (weight ``a_ij =
   coupling``, 0.25) from one earlier follower j, drawn among those whose target lies within
   1.8 s of its own (the nearest earlier one when none does).
4. **Pinning, solved for exact targets.** The containment targets are ``W X`` with
   ``W = (L + G)^-1 G``.  ``W X = P`` holds exactly when, for every follower,
   ``sum_r g_ir x_r = g_i p_i + sum_j a_ij (p_i - p_j)``.  Choose ``g_ir = g * beta_r(q_i)``, with
   ``g = pinning_gain`` (1) and ``beta(q_i)`` the barycentric coordinates of the aim point
   ``q_i = p_i + (1/g) sum_j a_ij (p_i - p_j)`` in the simplex of a Delaunay triangulation of the
   leaders that contains it: then ``sum_r g_ir x_r = g q_i`` and ``g_i = g``, which is the
   condition above.  So follower i is pinned to at most k + 1 leaders (those of its simplex) and
   its target is exactly the lattice point p_i.  ``q_i`` must lie in the hull: its offset from
   p_i is ``a_ij |p_i - p_j| / g <= 0.45 s`` for a tree edge within 1.8 s, less than the depth
   ``s / 2`` of p_i; an edge that would push q_i within 10 % of p_i's depth from the boundary has
   its weight reduced until it does not.
5. **Why the targets stay 2 d_s apart for all time.** Distinct lattice points are at least s
   apart, so the targets at t = 0 are at least ``s = 2.2 d_s`` apart.  The leaders move as
   ``x_r(t) = e^(S t) x_r(0)`` with e^(S t) orthogonal (S skew-symmetric), so the targets
   ``W X(t) = W X(0) e^(S^T t)`` rotate rigidly and every pairwise distance is constant.  After
   the weights are rounded (to 1e-6), W is recomputed from the written numbers and the minimum
   pairwise target distance is checked against 2 d_s.
6. **Initial states.** A Fibonacci sphere of N points, randomly rotated, of radius
   ``R0 = R + shell_gap`` (1 m), enlarged until the points are at least s apart, so every
   follower starts outside the hull.  ``assignment = "optimal"`` (default) gives the followers
   the starts of least total squared distance to their targets (few crossing paths; on the
   N = 10 scenes measured the pairs still come closer than d_s without the CBF, so it has work
   as they converge); ``"random"`` assigns them at random (every follower crosses the others'
   paths; the reference layer then stops more often on a collapsed step).
7. **Origin.** ``z = R0 + 5`` m (at least R + 6 m): the SAAR transient after the attack onset
   takes reference states a few metres from the hull (up to 4 m from the centre in the paper
   scene).

``[integration]`` is the compiled fixed-grid BDF2 with its error control, at step_tol 3e-4 (the
adaptive Radau solver stalls on packed swarms, where many CBF constraints switch at once; at
1e-3 the attack onset of a 30-follower swarm parts it from the run tightened tenfold by up to
0.5 m, at 3e-4 by 18 mm; see README "Numerics").  ``controller.input_bound`` (50 per component, about four times the largest
input of the paper scene) bounds every CBF QP: without it, a packed swarm's infeasible QPs at the
attack onset pass ever larger velocities down the backward scheme.  ``[physics.margin]`` is
copied from ``scenes/paper.toml`` (measured on the paper scene; measure a generated scene with
``saar-mj margin`` before relying on it); ``[physics]`` timestep and control period are 1 ms, and
``start = "hover"``: the bodies start at the reference's initial positions at rest, which lies inside the
body certificate's safe set (at rest a pair's barrier is ``sqrt(2 A (r - D)) >= 0`` wherever ``r >= D``, and
the shell's starts are farther apart than D and higher than D_floor; the run counts any that are not).  On
the reference's own velocity (up to 15 m/s on the outer shell) bodies on opposite sides of the shell close
faster than a quadrotor pair can brake over the distance between them (``start = "reference"`` runs it so).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, SceneError
from .graph import containment_weights
from .leader_hull import (LeaderHull, ball_volume, fibonacci_sphere, lattice_candidates, min_point_distance,
                          random_rotation, unit_leaders)
from .scenario import PAPER_SCENE, parse_scene, read_toml
from .scenario.writer import dumps_scene, write_scene

PAPER_S = [[0.0, -2.0, 1.0], [2.0, 0.0, 1.0], [-1.0, -1.0, 0.0]]

GENERATED_INTEGRATION = {"method": "bdf2", "step": 0.001, "step_tol": 0.0003, "output_rate": 1000.0,
                         "qp_solver": "exact"}

DEFAULTS: dict[str, Any] = {
    "d_s": 0.3,  # m
    "duration": 20.0,  # s
    "spacing_factor": 2.2,  # lattice spacing of the targets, in units of d_s (must be >= 2)
    "coupling": 0.25,  # a_ij of the follower tree
    "pinning_gain": 1.0,  # g_i = sum_r g_ir
    "shell_gap": 1.0,  # m between the leader radius and the initial shell
    "cond_max": 10.0,  # largest condition number of B_i
    "link_radius": 1.8,  # tree edges reach this many lattice spacings
    "input_bound": 50.0,  # |u_ik| bound of the CBF QPs
}
ASSIGNMENTS = ("optimal", "random")  # which start on the shell each follower gets

_DIGITS_MATRIX = 2  # A_i, B_i
_DIGITS_WEIGHT = 6  # a_ij, g_ir
_DIGITS_LEADER = 6  # m
_DIGITS_STATE = 4  # m


# --------------------------------------------------------------------------------------------
# Followers


def _sample_A(rng: np.random.Generator) -> np.ndarray:
    while True:
        A = np.diag(rng.uniform(-3.0, -0.5, 3))
        off = [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
        present = rng.random(6) < 0.5
        mag = rng.uniform(0.0, 1.0, 6)
        sign = np.where(rng.random(6) < 0.25, -1.0, 1.0)
        for (a, b), p, v, sg in zip(off, present, mag, sign):
            if p:
                A[a, b] = sg * v
        A = np.round(A, _DIGITS_MATRIX) + 0.0
        if np.linalg.eigvals(A).real.max() <= -0.1:
            return A


def _sample_B(rng: np.random.Generator, cond_max: float) -> np.ndarray:
    while True:
        kind = rng.choice(3, p=[0.5, 0.25, 0.25])
        B = np.eye(3)
        if kind == 1:  # the paper's B_2 family: a mixing block on two axes
            i, j = sorted(int(v) for v in rng.choice(3, 2, replace=False))
            a, b = rng.uniform(0.5, 1.0, 2)
            B[i, i] = B[j, j] = a
            B[i, j] = B[j, i] = b
        elif kind == 2:  # near identity
            B = B + rng.uniform(-0.3, 0.3, (3, 3))
        B = np.round(B, _DIGITS_MATRIX) + 0.0
        if np.linalg.cond(B) <= cond_max:
            return B


def _sample_attack(rng: np.random.Generator, amp_max: float) -> dict[str, list[float]]:
    amp = rng.uniform(1.0, amp_max, 3) * np.where(rng.random(3) < 0.5, -1.0, 1.0)
    rate = rng.uniform(0.04, 0.17, 3)
    return {"amp": [float(v) for v in np.round(amp, 1)], "rate": [float(v) for v in np.round(rate, 2)]}


def _matrix(A: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in A]


def _vector(v: np.ndarray) -> list[float]:
    return [float(x) for x in v]


# --------------------------------------------------------------------------------------------
# The scene


def _check_count(value: Any, flag: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{flag}: must be a whole number, got {value!r}")
    if value < 1:
        raise InputError(f"{flag}: must be at least 1, got {value}")
    return int(value)


def _paper_margin() -> dict:
    """[physics.margin] of scenes/paper.toml (none when it cannot be read)."""
    try:
        paper = read_toml(PAPER_SCENE, "scene")
    except (OSError, SceneError):
        return {}
    return dict(paper.get("physics", {}).get("margin", {}))


PAPER_LEADER_RADIUS = 0.7 * 3 ** 0.5  # m, circumradius of the paper scene's leader tetrahedron


def generate_scene(N: int, M: int, seed: int, **options: Any) -> dict:
    """A scene with N followers and M leaders drawn from ``seed`` (see the module docstring).

    Options (defaults in :data:`DEFAULTS`): ``d_s``, ``duration``, ``spacing_factor``,
    ``coupling``, ``pinning_gain``, ``shell_gap``, ``cond_max``, ``link_radius``, ``input_bound``, ``name`` and
    ``assignment`` (one of :data:`ASSIGNMENTS`).
    Raises :class:`InputError` naming the command-line flag for a bad N, M, seed or option.
    """
    N, M, seed, name, assignment, opt = _checked_options(N, M, seed, options)
    d_s = float(opt["d_s"])
    s = float(opt["spacing_factor"]) * d_s
    rng_dyn, rng_att, rng_graph, rng_layout = (np.random.default_rng(ss)
                                               for ss in np.random.SeedSequence(seed).spawn(4))

    hull = LeaderHull(unit_leaders(M))
    R, Yp, depth_p = _target_points(hull, N, s, rng_layout)  # steps 1-2
    X0 = np.round(R * hull.unit, _DIGITS_LEADER) + 0.0  # [M, 3]
    P = Yp @ hull.V.T if hull.k else np.zeros((N, 3))  # [N, 3] target points at t = 0
    adjacency, pinning = _tree_and_pinning(hull, R, Yp, depth_p, s, opt, rng_graph)  # steps 3-4
    R0, x0 = _initial_states(P, R, s, opt, assignment, rng_layout)  # step 6
    followers = _followers(R, x0, opt, rng_dyn, rng_att)

    margin = _paper_margin()
    physics: dict[str, Any] = {"timestep": 0.001, "control_period": 0.001, "start": "hover"}  # inside the safe set
    if margin:
        physics["margin"] = margin
    target_sep = min_target_distance_arrays(adjacency, pinning, X0)
    scene = {
        "scene": {"name": name or f"gen-n{N}-m{M}-s{seed}",
                  "description": _description(N, M, seed, assignment, options, s, target_sep, R, R0),
                  "duration": float(opt["duration"]), "d_s": d_s,
                  "origin": [0.0, 0.0, round(R0 + 5.0, 3)]},  # step 7
        "integration": dict(GENERATED_INTEGRATION),
        "physics": physics,
        "leaders": {"S": [row[:] for row in PAPER_S], "x0": _matrix(X0)},
        "graph": {"adjacency": _matrix(adjacency), "pinning": _matrix(pinning)},
        "controller": {"c0": 5.0, "delta": 5.0, "input_bound": float(opt["input_bound"])},
        "attacks": {"start": 3.0, "exponent": "t"},
        "followers": followers,
    }

    # The design's promise (step 5), checked on the numbers that are written.
    if N > 1 and not target_sep >= 2.0 * d_s:
        raise RuntimeError(f"generated targets only {target_sep:.4g} m apart (< 2 d_s = {2 * d_s:g} m)")
    parse_scene(scene)  # controllability, regulator equation, reachability (Assumption 1), ...
    return scene


def _checked_options(N: Any, M: Any, seed: Any, options: dict) -> tuple[int, int, int, Any, str, dict]:
    """(N, M, seed, name, assignment, all options with their defaults), or InputError naming the flag."""
    N = _check_count(N, "--followers")
    M = _check_count(M, "--leaders")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"--seed: must be a non-negative whole number, got {seed!r}")
    seed = int(seed)
    name = options.pop("name", None)
    assignment = options.pop("assignment", "optimal")
    if assignment not in ASSIGNMENTS:
        raise InputError(f"--assignment: must be one of {', '.join(ASSIGNMENTS)}; got {assignment!r}")
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        known = ", ".join(sorted([*DEFAULTS, "assignment", "name"]))
        raise InputError(f"unknown option {unknown[0]!r}; options: {known}")
    opt = {**DEFAULTS, **options}
    for key, value in opt.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise InputError(f"--{key.replace('_', '-')}: must be a positive number, got {value!r}")
    if opt["spacing_factor"] < 2.0:
        raise InputError(f"--spacing-factor: must be at least 2 (targets 2 d_s apart), got {opt['spacing_factor']}")
    if M == 1 and N > 1:
        raise InputError(f"--leaders: one leader spans a single point, so {N} followers cannot have "
                         f"targets 2 d_s apart; use --leaders 2 or more")
    return N, M, seed, name, assignment, opt


def _target_points(hull: LeaderHull, N: int, s: float, rng: np.random.Generator) -> tuple[float, np.ndarray, np.ndarray]:
    """Steps 1-2: the smallest leader radius R whose hull holds N lattice points of spacing s at least
    s/2 deep, and those N deepest points (hull coordinates) with their depths."""
    k = hull.k
    rot = random_rotation(rng, k)
    offset = rng.random(k)
    min_depth = 0.5 * s
    if k == 0:
        R = 0.0
        Yc, dc = lattice_candidates(hull, R, s, rot, offset, min_depth)
    else:
        rho = s * (N / ball_volume(k)) ** (1.0 / k)
        R = max(1.0, 0.8 * (rho + min_depth) / hull.inradius)
        while True:
            Yc, dc = lattice_candidates(hull, R, s, rot, offset, min_depth)
            if len(Yc) >= N:
                break
            R *= 1.02
        R = round(R, 3)
        Yc, dc = lattice_candidates(hull, R, s, rot, offset, min_depth)
        while len(Yc) < N:  # rounding R down lost a candidate
            R = round(R + 0.001, 3)
            Yc, dc = lattice_candidates(hull, R, s, rot, offset, min_depth)
    order = np.lexsort((rng.random(len(Yc)), -np.round(dc, 9)))  # deepest first, random ties
    return R, Yc[order[:N]], dc[order[:N]]


def _tree_and_pinning(hull: LeaderHull, R: float, Yp: np.ndarray, depth_p: np.ndarray, s: float, opt: dict,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Steps 3-4: a random follower tree (adjacency [N, N]) and the pinning [N, M] that puts every
    containment target exactly on its lattice point."""
    N, M = len(Yp), len(hull.unit)
    a_nom, g = float(opt["coupling"]), float(opt["pinning_gain"])
    adjacency = np.zeros((N, N))
    pinning = np.zeros((N, M))
    for i in range(N):
        aim = Yp[i].copy()
        if i > 0:
            dist = np.linalg.norm(Yp[:i] - Yp[i], axis=1)
            near = np.flatnonzero(dist <= opt["link_radius"] * s)
            j = int(rng.choice(near)) if len(near) else int(np.argmin(dist))
            # a_ij |p_i - p_j| / g <= 0.9 depth(p_i): the aim point stays inside the hull.
            a = min(a_nom, 0.9 * g * depth_p[i] / max(dist[j], 1e-12))
            a = math.floor(a * 10**_DIGITS_WEIGHT) / 10**_DIGITS_WEIGHT
            if a > 0:
                adjacency[i, j] = a
                aim = Yp[i] + (a / g) * (Yp[i] - Yp[j])
        idx, w = hull.barycentric(aim, R)
        pinning[i, idx] = np.round(g * w, _DIGITS_WEIGHT)
        if pinning[i].sum() <= 0:  # cannot happen: the weights sum to g
            raise RuntimeError(f"follower {i + 1} has no leader weight")
    return adjacency, pinning


def _initial_states(P: np.ndarray, R: float, s: float, opt: dict, assignment: str,
                    rng: np.random.Generator) -> tuple[float, np.ndarray]:
    """Step 6: the shell radius R0 outside the hull and the followers' starts x0 [N, 3] on it."""
    N = len(P)
    R0 = R + float(opt["shell_gap"])
    if N == 1:
        U0 = np.array([[1.0, 0.0, 0.0]]) @ random_rotation(rng, 3).T
    else:
        U0 = fibonacci_sphere(N) @ random_rotation(rng, 3).T
        R0 = max(R0, 1.001 * s / min_point_distance(U0))
    perm = rng.permutation(N)  # drawn in both modes, so the rest of the stream is the same
    if assignment == "random":
        U0 = U0[perm]
    else:  # minimum total squared distance from start to target: few crossing paths
        from scipy.optimize import linear_sum_assignment

        cost = ((P[:, None, :] - R0 * U0[None, :, :]) ** 2).sum(axis=-1)
        _, cols = linear_sum_assignment(cost)
        U0 = U0[cols]
    R0 = round(R0, 3)
    return R0, np.round(R0 * U0, _DIGITS_STATE) + 0.0


def _followers(R: float, x0: np.ndarray, opt: dict, rng_dyn: np.random.Generator,
               rng_att: np.random.Generator) -> list[dict]:
    """The followers' tables: drawn dynamics and attacks, the observer rate scaled to the hull."""
    # The observer's adaptation rate dtheta_i = q_i |xi_i|^2 grows with the square of the hull's
    # size (zeta_i(0) = 0): q_i = 10 (R_paper / R)^2 keeps it at the paper scene's pace, so a large
    # hull does not make the observer gain exp(theta_i) explode.
    q_i = round(10.0 * min(1.0, (PAPER_LEADER_RADIUS / R) ** 2), 4) if R > 0 else 10.0
    followers = []
    for i in range(len(x0)):
        A = _sample_A(rng_dyn)
        B = _sample_B(rng_dyn, float(opt["cond_max"]))
        att_a = _sample_attack(rng_att, 12.0)
        att_ol = _sample_attack(rng_att, 5.5)
        followers.append({
            "name": str(i + 1), "A": _matrix(A), "B": _matrix(B),
            "Q": _matrix(3.0 * np.eye(3)), "U": _matrix(np.eye(3)), "x0": _vector(x0[i]),
            "q": q_i, "alpha": 1.0, "c": 0.01, "attack_a": att_a, "attack_ol": att_ol,
        })
    return followers


def _description(N: int, M: int, seed: int, assignment: str, options: dict, s: float, target_sep: float,
                 R: float, R0: float) -> str:
    """The scene's description: the command that makes it again and what it holds."""
    flags = f"--followers {N} --leaders {M} --seed {seed}"
    if assignment != "optimal":
        flags += f" --assignment {assignment}"
    for key, value in options.items():
        if value != DEFAULTS[key]:
            flags += f" --{key.replace('_', '-')} {value}" if key in ("d_s", "duration") else f" {key}={value}"
    plural = lambda n, word: f"{n} {word}" + ("s" if n != 1 else "")  # noqa: E731
    targets = (f"targets on a lattice of spacing {s:g} m (min {target_sep:.4g} m apart)" if N > 1
               else "one target")
    return (f"generated by `saar-mj scene generate {flags}`: {plural(N, 'follower')}, "
            f"{plural(M, 'leader')} on radius {R:g} m, {targets}, followers starting on a {R0:g} m shell")


def min_target_distance_arrays(adjacency: np.ndarray, pinning: np.ndarray, leaders_x0: np.ndarray) -> float:
    """Smallest pairwise distance of the containment targets W X(0), W = (L + G)^-1 G (inf for N = 1).

    S is skew-symmetric in the paper, so this distance is the same at every time."""
    W = containment_weights(np.asarray(adjacency, float), np.asarray(pinning, float))
    return min_point_distance(W @ np.asarray(leaders_x0, float))


def min_target_distance(scene: dict) -> float:
    """:func:`min_target_distance_arrays` of a TOML-shaped scene dict."""
    return min_target_distance_arrays(scene["graph"]["adjacency"], scene["graph"]["pinning"], scene["leaders"]["x0"])


# --------------------------------------------------------------------------------------------
# Command line (wired into saar_mj.cli by add_parser / cmd_scene)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``scene`` (with the ``generate`` sub-command) to the CLI's subparsers."""
    scene = subparsers.add_parser("scene", help="scene files: generate a random heterogeneous scene",
                                  description="Scene-file tools.")
    ssub = scene.add_subparsers(dest="scene_command", required=True, metavar="{generate}")
    gen = ssub.add_parser(
        "generate", help="write a random scene with N followers and M leaders",
        description="Generate a valid scene: heterogeneous stable followers around the paper's families, "
                    "the paper's attack family, a random follower tree and a pinning solved so that the "
                    "containment targets are lattice points at least 2 d_s apart for all time. The same "
                    "N, M and seed give the same file.")
    gen.add_argument("--followers", type=int, required=True, metavar="N", help="number of followers (>= 1)")
    gen.add_argument("--leaders", type=int, required=True, metavar="M",
                     help="number of leaders (>= 1; >= 2 when N > 1, >= 4 for a hull with volume)")
    gen.add_argument("--seed", type=int, default=0, help="random seed (>= 0, default 0)")
    gen.add_argument("--out", type=Path, default=None, metavar="FILE", help="scene file to write (default: stdout)")
    gen.add_argument("--force", action="store_true", help="replace FILE if it exists")
    gen.add_argument("--d-s", dest="d_s", type=float, default=DEFAULTS["d_s"],
                     help=f"safety distance in m (default {DEFAULTS['d_s']})")
    gen.add_argument("--duration", type=float, default=DEFAULTS["duration"],
                     help=f"run length in s (default {DEFAULTS['duration']})")
    gen.add_argument("--assignment", choices=ASSIGNMENTS, default="optimal",
                     help="which start on the outer shell each follower gets: optimal (least total squared "
                          "distance to the targets, default) or random")
    return scene


def cmd_scene(args) -> int:
    """Handler of ``saar-mj scene ...``; raises InputError (exit status 2) on bad input."""
    command = getattr(args, "scene_command", "generate")
    if command != "generate":
        raise InputError(f"scene: unknown sub-command {command!r}; choose generate")
    N = getattr(args, "followers", None)
    M = getattr(args, "leaders", None)
    _check_count(N, "--followers")
    _check_count(M, "--leaders")
    options = {}
    for key in ("d_s", "duration", "assignment"):
        value = getattr(args, key, None)
        if value is not None:
            options[key] = value
    scene = generate_scene(N, M, getattr(args, "seed", 0), **options)
    out = getattr(args, "out", None)
    if out is None or str(out) == "-":
        sys.stdout.write(dumps_scene(scene))
        return 0
    path = write_scene(scene, out, force=getattr(args, "force", False))
    print(f"wrote {path}: {scene['scene']['description']}")
    return 0
