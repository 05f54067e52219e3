"""The run's entry points built ahead of time (saar_mj.aot): a warm run imports no numba, the
code built ahead of time gives numba's outputs bit for bit, and a broken or stale module is never
imported.  Each check that needs a fresh process runs one; the modules are those `saar-mj
compile` built (scripts/setup.sh), and a check builds them first where they are missing."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from saar_mj import aot, compiled

pytestmark = pytest.mark.skipif(aot.cannot_build() is not None or compiled.aot_place() is None,
                                reason="nothing can be built ahead of time here")


def _python(code: str, env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MUJOCO_GL": "disable", **(env or {})})
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def built():
    """Every part built for the current sources in the kernel cache folder."""
    folder, digest = compiled.aot_place()
    missing = [part for part in aot.PARTS if not aot.module_path(folder, part, digest).is_file()]
    assert not aot.build(folder, digest, missing, compiled.usable_cores())
    return folder, digest


def test_entry_points_have_the_types_numba_compiled_for_a_run(built):
    """The table's signatures are those numba's cache holds after `saar-mj compile` (each kernel
    called by a run of every kind): an argument added to a period without the table fails here."""
    from numba.core import sigutils

    from saar_mj.saar import jit

    jit.load()
    for name, (module, signature) in aot.ENTRY_POINTS.items():
        kernel = getattr(__import__(module, fromlist=[name]), name)
        args, _ = sigutils.normalize_signature(signature)
        cached = compiled._cached_signatures(kernel)
        assert cached, f"{module}.{name} is not in numba's cache (run saar-mj compile)"
        assert list(args) in [list(sig) for sig in cached], (name, args, cached)


RUNS = """
import json, sys
import numpy as np
from dataclasses import replace
from saar_mj.runner import resolve_scene, run_scene
from saar_mj.saar import jit
if sys.argv[1] == "jit":
    jit.load()  # numba's dispatchers in place of the code built ahead of time
sc = resolve_scene(None)
kinds = {"sequential": (sc, "none"), "joint": (sc.with_(safety=replace(sc.safety, scheme="joint")), "none"),
         "pointmass": (sc, "pointmass"), "quadrotor": (sc, "quadrotor"),
         "closed": (sc.with_(physics=replace(sc.physics, loop="closed")), "pointmass")}
arrays = {}
for name, (scene, body) in kinds.items():
    r = run_scene(scene, body=body, duration=0.4, progress=False)
    arrays.update({f"{name}.{k}": np.asarray(v) for k, v in r.trajectory.items() if np.asarray(v).dtype != object})
    arrays[f"{name}.summary"] = np.array(json.dumps({k: v for k, v in r.summary.items() if "wall" not in k
                                                     and k not in ("real_time_factor", "integrator")}, default=str))
np.savez(sys.argv[2], **arrays)
print(json.dumps(sorted(m for m in ("numba", "mujoco") if m in sys.modules)))
"""


def test_ahead_of_time_and_numba_give_the_same_bits(built, tmp_path):
    """Short runs of each kind (sequential and joint schemes without bodies, point masses and
    quadrotors on the reference, point masses in the closed loop) give bit-identical arrays and
    summaries through the modules and through numba's dispatchers; only the second imports numba."""
    script = tmp_path / "runs.py"
    script.write_text(RUNS)
    modules = {}
    for path in ("aot", "jit"):
        proc = subprocess.run([sys.executable, str(script), path, str(tmp_path / f"{path}.npz")], capture_output=True,
                              text=True, timeout=900, env={**os.environ, "MUJOCO_GL": "disable"})
        assert proc.returncode == 0, proc.stderr
        modules[path] = json.loads(proc.stdout.strip().splitlines()[-1])
    assert modules == {"aot": ["mujoco"], "jit": ["mujoco", "numba"]}
    a, b = np.load(tmp_path / "aot.npz"), np.load(tmp_path / "jit.npz")
    assert sorted(a.files) == sorted(b.files) and any(f.startswith("closed.") for f in a.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("body, mujoco", [("none", False), ("pointmass", True), ("quadrotor", True)])
def test_a_warm_run_imports_no_numba(built, tmp_path, body, mujoco):
    """A `saar-mj run` whose modules are built imports no numba (and, without bodies, no MuJoCo);
    the same run with numba's dispatchers forced in place does import it (the probe sees it)."""
    run = (f"from saar_mj.cli import main\nassert main(['run', '--body', {body!r}, '--duration', '0.2', '--quiet', "
           f"'--out', {str(tmp_path / 'out')!r}]) == 0\nimport sys\nprint('numba' in sys.modules, 'mujoco' in sys.modules)")
    proc = _python(run)
    assert proc.stdout.split()[-2:] == ["False", str(mujoco)]
    assert "saar-mj:" not in proc.stderr  # nothing built, compiled or sent to numba
    forced = _python("from saar_mj.saar import jit\njit.load()\n" + run)
    assert forced.stdout.split()[-2] == "True"


def _copy(module: Path, to: Path) -> Path:
    """A module file and its stamp copied to the module path ``to``."""
    to.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(module, to)
    shutil.copy(aot.stamp(module), aot.stamp(to))
    return to


def test_a_broken_or_stale_module_is_not_imported(built, tmp_path):
    """A module whose bytes are not those its build stamped (cut short), one without a stamp, and
    one built for other sources (renamed to another digest's name: its initialisation function
    names its own) are not imported: load() answers None.  The module built for these sources,
    copied with its stamp, is."""
    folder, digest = built
    good = aot.module_path(folder, "sequential", digest)
    cut = _copy(good, aot.module_path(tmp_path / "cut", "sequential", digest))
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 3])
    assert aot.load(tmp_path / "cut", "sequential", digest) is None
    bare = aot.module_path(tmp_path / "bare", "sequential", digest)
    bare.parent.mkdir()
    shutil.copy(good, bare)
    assert aot.load(tmp_path / "bare", "sequential", digest) is None
    other = "0" * 16
    _copy(good, aot.module_path(tmp_path / "stale", "sequential", other))
    assert aot.load(tmp_path / "stale", "sequential", other) is None
    assert aot.load(tmp_path / "stale", "sequential", digest) is None  # no module of these sources there
    _copy(good, aot.module_path(tmp_path / "copy", "sequential", digest))
    assert aot.load(tmp_path / "copy", "sequential", digest) is not None


FALLBACK = """
import sys
from saar_mj import aot, compiled
from saar_mj.runner import resolve_scene
from saar_mj.design import design
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions
sc = resolve_scene(None)
kernels = compiled.run_kernels(build_reference(sc, design(sc), ControllerOptions()), sc, "none")
{patch}
print(compiled.ahead_of_time(kernels), "numba" in sys.modules)
"""


@pytest.mark.parametrize("patch, says", [
    ("aot.cannot_build = lambda: 'no C compiler (cc or gcc) found'", "no C compiler"),
    ("aot.build = lambda folder, digest, parts, workers: {parts[0]: 'error: gcc failed'}", "gcc failed")])
def test_without_a_compiler_or_on_a_failed_build_a_run_takes_numbas_path(tmp_path, patch, says):
    """With an empty cache folder and no way to build (no compiler, or a build that fails), the run
    is told so in one line and keeps numba's path (nothing bound, numba not imported yet: its
    kernels compile or load as before)."""
    proc = _python(FALLBACK.format(patch=patch), env={"NUMBA_CACHE_DIR": str(tmp_path / "empty")})
    assert proc.stdout.split()[-2:] == ["False", "False"]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("saar-mj:")]
    assert len([line for line in lines if "no code built ahead of time" in line]) == 1 and says in proc.stderr


def test_a_call_with_other_types_goes_to_numba_not_to_the_module(built, tmp_path):
    """The modules' wrappers do not check their arguments (a float32 array can crash the process),
    so an entry point's first call is checked against the table: the types a run passes are taken,
    any other dtype, layout, rank or scalar kind is named, and that call goes to numba instead (in a
    cache folder of its own: the install's keeps the run's variants only)."""
    x = np.arange(24.0).reshape(2, 4, 3)
    assert aot.type_mismatch("_min_distance2", (x,)) is None
    assert "not a C-contiguous 3-d float64" in aot.type_mismatch("_min_distance2", (x.astype(np.float32),))
    assert "not a C-contiguous" in aot.type_mismatch("_min_distance2", (x[:, ::2, :],))
    assert "not a C-contiguous" in aot.type_mismatch("_min_distance2", (x[0],))
    assert "2 arguments" in aot.type_mismatch("_min_distance2", (x, x))
    ints = np.zeros((1, 3), dtype=np.int64)
    period = [np.zeros(3)] * 3 + [ints] * 3 + [np.zeros((1, 3))] * 5 + [np.zeros(3)] + [np.zeros((1, 3))] * 4 \
        + [np.zeros(3), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=bool), True]
    assert aot.type_mismatch("_pointmass_period", tuple(period)) is None
    assert "argument 20 is int" in aot.type_mismatch("_pointmass_period", tuple(period[:19] + [1]))
    assert "argument 19 is not a C-contiguous 1-d bool" in aot.type_mismatch("_pointmass_period",
                                                                            tuple(period[:18] + [True, True]))
    folder, digest = built
    _copy(aot.module_path(folder, "sequential", digest), aot.module_path(tmp_path, "sequential", digest))
    proc = _python(f"""
import numpy as np
from saar_mj import compiled
from saar_mj.metrics import _min_distance2
assert compiled.ahead_of_time([_min_distance2], build_missing=False)
x = np.random.default_rng(0).random((3, 4, 3))
print(_min_distance2(x.astype(np.float32)), _min_distance2(x))""", env={"NUMBA_CACHE_DIR": str(tmp_path)})
    assert "numba compiles it instead" in proc.stderr and len(proc.stdout.split()) == 2
