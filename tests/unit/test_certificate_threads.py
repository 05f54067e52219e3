"""The body certificate on several threads is the serial kernel: the same rows in the same order, the same
answers, codes, backups and counts; the rule that picks it and the option that overrides the rule."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from saar_mj.errors import SceneError
from saar_mj.scenario import PAPER_SCENE, load_scene
from saar_mj.sim import certificate_threads as ct
from saar_mj.sim.certificate import BodyCertificate, body_bounds
from saar_mj.sim.scene import build_model
from saar_mj.sim.tracking import make_tracker


@pytest.fixture(scope="module")
def bounds():
    sc = load_scene(PAPER_SCENE)
    return body_bounds(make_tracker(build_model(sc, "quadrotor")), sc.physics.control_period), sc.d_s


def _certificate(bounds, N):
    """A quadrotor certificate for N bodies (the paper's attitude plant, its motor states laid out N times)."""
    b, d_s = bounds
    b = replace(b, plant=replace(b.plant, act=np.arange(4 * N, dtype=np.int64).reshape(N, 4)))
    return BodyCertificate(b, d_s, N)


def _states(cert, rng, N, steps):
    """Random swarms, sparse and slow (pairs screened out) to dense and fast (rows inside D, backups), then the
    states of a run of the certificate on double integrators drawn to one point (a squeeze)."""
    V = cert.bounds.V
    for spread, speed in ((60.0, 0.3), (6.0, 4.0), (3.0, 8.0), (1.5, 8.0)):
        p = rng.uniform(0.0, spread, size=(N, 3)) + [0.0, 0.0, 5.0]
        v = rng.uniform(-speed, speed, size=(N, 3))
        cert.reset(0.5 * rng.dirichlet(np.ones(len(V)), size=N) @ V)
        yield p, v, rng.dirichlet(np.ones(len(V)), size=N) @ V * 1.5
    g = np.arange(N)
    p = 1.5 * np.c_[g % 4, (g // 4) % 4, g // 16] + [0.0, 0.0, 5.0]
    v = np.zeros((N, 3))
    cert.reset()
    centre = p.mean(axis=0)
    for _ in range(steps):
        yield p, v, 8.0 * (centre - p) - 1.0 * v
        p, v = p + 1e-3 * v + 0.5e-6 * cert._acc, v + 1e-3 * cert._acc


def _answer(cert):
    """What a call left: acc, code, rows changed, backup, h < 0 count, and every agent's pair and floor rows."""
    nrow = cert._scratch[0].copy()
    rows = [(cert._G[i, :n].copy(), cert._b[i, :n].copy(), cert._j[i, :n].copy()) for i, n in enumerate(nrow)]
    return (cert._acc.copy(), cert._code.copy(), cert._rows.copy(), cert._out.backup, int(cert._counts[0]),
            int(cert._counts[1]), nrow, rows)


def _differences(serial, threaded) -> list[str]:
    """What differs between two :func:`_answer`: accelerations beyond 1e-9, any code, flag, count or row."""
    out = []
    if not np.allclose(serial[0], threaded[0], rtol=0, atol=1e-9):
        out.append("acc")
    for name, k in (("code", 1), ("rows changed", 2), ("backup", 3), ("h < 0", 4), ("backups", 5), ("nrow", 6)):
        if not np.array_equal(serial[k], threaded[k]):
            out.append(name)
    if "nrow" not in out:
        for i, (x, y) in enumerate(zip(serial[7], threaded[7])):
            if not all(np.array_equal(a, b) for a, b in zip(x, y)):
                out.append(f"rows of agent {i}")
                break
    return out


def _both(cert, threads, p, v, a_nom):
    """From one state (the buffers restored in between): the serial kernel's answer, then the threaded one's."""
    saved = [x.copy() for x in cert.buffers]
    cert(p, v, a_nom)
    serial = _answer(cert)
    after = [x.copy() for x in cert.buffers]
    for x, y in zip(cert.buffers, saved):
        x[:] = y
    ct.certify(cert, threads, p, v, a_nom)
    return serial, _answer(cert), after


@pytest.mark.parametrize("N, T", [(30, 2), (100, 2), (100, 3)])
def test_the_threads_give_the_serial_answers(bounds, N, T):
    """On random swarms and along a squeeze, the threaded kernel (T ranges of pairs and agents) gives every agent
    the serial rows in the serial order, the same accelerations (1e-9), codes, changed rows, backups and h < 0
    counts; the states met QPs, backups and pairs with h < 0 (so the comparison is not empty)."""
    cert, threads = _certificate(bounds, N), ct.ThreadRows(N, T)
    rng = np.random.default_rng(5)
    seen = {"qp": 0, "backup": 0, "outside": 0}
    for p, v, a_nom in _states(cert, rng, N, 120):
        serial, threaded, _ = _both(cert, threads, p, v, a_nom)
        assert _differences(serial, threaded) == []
        seen["qp"] += int((serial[1] == 2).any())
        seen["backup"] += int(serial[3])
        seen["outside"] += int(serial[4] > 0)
    assert min(seen.values()) > 0, seen


def test_a_lost_range_or_a_wrong_merge_order_is_seen(bounds):
    """The comparison can fail: ranges of first agents that leave the last agent's pairs out, or one thread's rows
    put before the other's in every agent's QP, differ from the serial answer."""
    N = 30
    cert, threads = _certificate(bounds, N), ct.ThreadRows(N, 2)
    rng = np.random.default_rng(5)
    states = list(_states(cert, rng, N, 0))[:3]
    lost = ct.ThreadRows(N, 2)
    lost.split[-1] = N // 2 + 5  # the pairs of the first agents from N / 2 + 5 on left out
    for p, v, a_nom in states:
        serial, threaded, _ = _both(cert, lost, p, v, a_nom)
        if "nrow" in _differences(serial, threaded):
            break
    else:
        pytest.fail("a lost range of pairs was not seen")
    swapped = 0
    for p, v, a_nom in states:
        serial, threaded, _ = _both(cert, threads, p, v, a_nom)
        assert _differences(serial, threaded) == []
        moved = threads.buffers[1][N * N:N * N + N]  # thread 1's rows per agent (ThreadRows' layout)
        rows = []
        for i, (G, b, J) in enumerate(threaded[7]):
            k = int((J >= 0).sum() - moved[i])  # thread 0's pair rows come first, then thread 1's, then the floor
            order = np.r_[k:k + moved[i], 0:k, k + moved[i]:len(J)].astype(int)
            rows.append((G[order], b[order], J[order]))
        wrong = threaded[:7] + (rows,)
        swapped += any(d.startswith("rows of agent") for d in _differences(serial, wrong))
    assert swapped > 0


def test_the_rule_and_its_override(monkeypatch):
    """auto: every available thread for quadrotor swarms from THREADS_FROM_N on, else the serial kernel; a number
    is taken as it is (at most N - 1 ranges); point masses are always serial; NUMBA_NUM_THREADS caps auto."""
    monkeypatch.setattr(ct.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.delenv("NUMBA_NUM_THREADS", raising=False)
    n = ct.THREADS_FROM_N
    assert ct.certificate_threads("auto", n, "quadrotor") == 2
    assert ct.certificate_threads("auto", n - 1, "quadrotor") == 1
    assert ct.certificate_threads("auto", 100, "pointmass") == 1
    assert ct.certificate_threads(1, 100, "quadrotor") == 1
    assert ct.certificate_threads(3, 4, "quadrotor") == 3 and ct.certificate_threads(8, 4, "quadrotor") == 3
    monkeypatch.setenv("NUMBA_NUM_THREADS", "1")
    assert ct.certificate_threads("auto", 100, "quadrotor") == 1
    split = ct.pair_split(100, 2)
    assert split[0] == 0 and split[-1] == 99
    pairs = [sum(100 - 1 - i for i in range(a, b)) for a, b in zip(split[:-1], split[1:])]
    assert abs(pairs[0] - pairs[1]) <= 100


@pytest.mark.parametrize("value", [0, -2, 1.5, True, "two"])
def test_the_option_is_checked(tmp_path, value):
    import tomllib

    import tomli_w

    with open(PAPER_SCENE, "rb") as fh:
        data = tomllib.load(fh)
    data.setdefault("physics", {})["certificate_threads"] = value
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(SceneError) as info:
        load_scene(path)
    msg = str(info.value)
    assert info.value.field == "physics.certificate_threads" and str(path) in msg and "auto" in msg, msg


def test_the_option_is_read(tmp_path):
    import tomllib

    import tomli_w

    with open(PAPER_SCENE, "rb") as fh:
        data = tomllib.load(fh)
    assert load_scene(PAPER_SCENE).physics.certificate_threads == "auto"
    data.setdefault("physics", {})["certificate_threads"] = 2
    path = tmp_path / "two.toml"
    path.write_text(tomli_w.dumps(data))
    assert load_scene(path).physics.certificate_threads == 2


def test_inputs_of_another_size_are_refused_before_the_kernel_reads_them(bounds):
    """The compiled kernels read N rows of every input and the threads' buffers without a bounds check: a swarm,
    a state or thread rows of another size is a ValueError that names the input, and the buffers are untouched."""
    N = 30
    cert = _certificate(bounds, N)
    p = np.zeros((N, 3))
    p[:, 0] = np.arange(N)
    v, a_nom = np.zeros((N, 3)), np.zeros((N, 3))
    saved = [x.copy() for x in cert.buffers]
    with pytest.raises(ValueError, match="threads: rows for 31 agents, the certificate has 30"):
        ct.certify(cert, ct.ThreadRows(N + 1, 2), p, v, a_nom)
    with pytest.raises(ValueError, match=r"certificate input p: .*shape \(30, 3\), got float64 \(29, 3\)"):
        ct.certify(cert, ct.ThreadRows(N, 2), p[:-1], v, a_nom)
    with pytest.raises(ValueError, match="certificate input v: .*got float32"):
        cert(p, v.astype(np.float32), a_nom)
    R, qv, act = cert.trimmed()
    with pytest.raises(ValueError, match="certificate input R"):
        cert(p, v, a_nom, (R[:, :2], qv, act))
    with pytest.raises(ValueError, match="certificate input act: 119 motor states"):
        cert(p, v, a_nom, (R, qv, act[:-1]))
    for x, y in zip(cert.buffers, saved):
        np.testing.assert_array_equal(x, y)
    ct.certify(cert, ct.ThreadRows(N, 2), p, v, a_nom)  # the right sizes pass


_LOADED = """
from dataclasses import replace
import numpy as np
from saar_mj.runner import resolve_scene, run_scene
from saar_mj.sim import certificate_threads as ct
from saar_mj.sim.certificate import BodyCertificate, body_bounds
from saar_mj.sim.scene import build_model
from saar_mj.sim.tracking import make_tracker
sc = resolve_scene(None)
b = body_bounds(make_tracker(build_model(sc, "quadrotor")), sc.physics.control_period)
N = 30
cert = BodyCertificate(replace(b, plant=replace(b.plant, act=np.arange(4 * N).reshape(N, 4))), sc.d_s, N)
p = np.zeros((N, 3))
p[:, 0] = np.arange(N)
out = ct.certify(cert, ct.ThreadRows(N, 2), p, np.zeros((N, 3)), np.zeros((N, 3)))
run = run_scene(sc.with_(duration=0.02, physics=replace(sc.physics, certificate_threads=2)), body="quadrotor",
                progress=False)
print(run.summary["contacts_pairs"], bool(np.isfinite(out.acc).all()))
"""


def test_the_threaded_kernels_run_when_loaded_from_the_cache():
    """A new process loads _certify_threads (the tests above compiled it) and the threaded control period (compiled
    by `saar-mj compile`) from numba's cache and calls them: this runs only with numba's thread pool started first
    (launch_threads); without it the first call of _certify_threads crashes the process."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _LOADED], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-1500:]
    assert proc.stdout.split() == ["0", "True"]
