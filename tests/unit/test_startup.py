"""What a command loads before it starts, and where the compiled kernels are cached.

Each check runs a fresh interpreter, since this test process has imported everything already.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HEAVY = ("mujoco", "numba", "llvmlite", "scipy.linalg", "scipy.integrate", "scipy.optimize", "scipy.signal",
         "scipy.sparse", "scipy.spatial", "OpenGL", "rerun", "trimesh", "osqp", "matplotlib")


def _python(code: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def _loaded_after(code: str) -> set[str]:
    proc = _python(code + "\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))")
    assert proc.returncode == 0, proc.stderr
    return set(json.loads(proc.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["sweep", "--help"]])
def test_help_loads_no_heavy_module(argv):
    loaded = _loaded_after(f"""
from saar_mj.cli import main
try:
    main({argv!r})
except SystemExit:
    pass""")
    assert "saar_mj.cli" in loaded  # the probe sees what the CLI imported
    assert not [m for m in HEAVY if m in loaded]


def test_a_run_loads_what_it_needs_only():
    """The reference layer needs neither MuJoCo nor scipy.signal; bodies need MuJoCo but not scipy.signal,
    and the fixed-grid integrators run without scipy.integrate and scipy.optimize.  Importing the
    kernel modules does not import numba (saar_mj.saar.jit defers it to a kernel's first use)."""
    loaded = _loaded_after("import saar_mj.runner, saar_mj.saar.stepper")
    assert "saar_mj.saar.kernel" in loaded and "saar_mj.metrics" in loaded
    assert not {"numba", "mujoco", "scipy.signal", "scipy.integrate", "scipy.optimize", "OpenGL"} & loaded
    loaded = _loaded_after("import saar_mj.sim.control_step, saar_mj.sim.closed_loop")
    assert "saar_mj.sim.certificate" in loaded and "numba" not in loaded
    loaded = _loaded_after("import saar_mj.saar.kernel as k; k.closed_loop_batch.overloads")
    assert "numba" in loaded  # inspecting a kernel's dispatcher imports it
    loaded = _loaded_after("import saar_mj.runner, saar_mj.sim.physics")
    assert "mujoco" in loaded and "scipy.signal" not in loaded


def test_a_paper_scene_run_imports_neither_scipy_integrate_nor_the_other_commands(tmp_path):
    """Radau is saar_mj.saar.radau, so `saar-mj run` of the paper scene does without scipy.integrate
    (and the scipy.optimize and scipy.special it imports), and it builds no parser of another
    sub-command (scene, sweep)."""
    loaded = _loaded_after(f"""
from saar_mj.cli import main
assert main(["run", "--body", "none", "--duration", "0.05", "--quiet", "--out", {str(tmp_path / "out")!r}]) == 0""")
    assert "saar_mj.saar.radau" in loaded and "saar_mj.runner" in loaded
    assert not {"scipy.integrate", "scipy.optimize", "scipy.special", "saar_mj.sweep", "saar_mj.generate"} & loaded
    assert "saar_mj.saar.stepper" not in loaded  # the fixed-grid integrators: an adaptive run does without them


def test_a_run_of_a_scene_solved_before_imports_no_scipy_linalg(tmp_path):
    """The first run of a scene solves its CARE with scipy.linalg and keeps the solution; the next
    (a fresh process) reads it back, factorises Radau's matrices with the same LAPACK loaded on its
    own and loads its kernels with numba's BLAS check deferred: scipy.linalg is never imported, and
    the trajectory is the first run's, bit for bit."""
    code = f"""
import json, sys, hashlib
from pathlib import Path
from saar_mj import riccati
riccati.store_folder = lambda: Path({str(tmp_path)!r})
from saar_mj.runner import run_scene
r = run_scene(None, body="none", duration=0.3, progress=False)
digest = hashlib.sha256(r.trajectory["x"].tobytes() + r.trajectory["u"].tobytes()).hexdigest()
print(json.dumps(["scipy.linalg" in sys.modules, digest]))"""
    runs = []
    for _ in range(2):
        proc = _python(code)
        assert proc.returncode == 0, proc.stderr
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    (first_linalg, first), (second_linalg, second) = runs
    assert first_linalg is True and second_linalg is False
    assert first == second


def test_a_run_without_video_loads_no_opengl(tmp_path):
    """`saar-mj run` renders nothing without --video, so MuJoCo is imported without a GL back end."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = f"""
import sys
from saar_mj import cli
cli.cmd_run = lambda args: __import__("saar_mj.sim.physics") and 0
cli.main(["run", "--out", {str(tmp_path / "out")!r}])
import json
print(json.dumps(sorted(sys.modules)))"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    loaded = set(json.loads(proc.stdout.strip().splitlines()[-1]))
    assert "mujoco" in loaded and "OpenGL" not in loaded


def test_read_only_package_caches_in_the_user_cache(tmp_path):
    """Where numba cannot write beside the sources, the kernels are cached (and found again) in
    $XDG_CACHE_HOME/saar-mj/numba-<digest of the kernel sources>.  The check's answer is forced to "read-only", since a
    permission bit does not stop root, who runs CI."""
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache"), "NUMBA_CACHE_DIR": ""}
    code = """
import os, sys
import saar_mj.compiled as c
c._package_writable = lambda: False
os.environ.pop("NUMBA_CACHE_DIR", None)
chosen = c.configure_cache()
import numpy as np
from saar_mj import metrics
announced = c.announce_compile([metrics._min_distance2], "the distance kernel")
d = metrics.min_pair_distance(np.array([[[0.0, 0, 0], [3.0, 4.0, 0]]]))
print(chosen, announced, d)"""
    first = _python(code, env)
    assert first.returncode == 0, first.stderr
    chosen, announced, d = first.stdout.split()
    import saar_mj.compiled as c

    assert Path(chosen) == tmp_path / "cache" / "saar-mj" / f"numba-{c.kernel_digest()}"
    assert announced == "True" and "compiling the distance kernel" in first.stderr
    assert "happens once" in first.stderr and "NumbaWarning" not in first.stderr
    assert float(d) == 5.0
    assert list(Path(chosen).rglob("metrics._min_distance2*.nbi"))  # numba wrote its cache there
    second = _python(code, env)
    assert second.returncode == 0, second.stderr
    assert second.stdout.split()[1] == "False" and "compiling" not in second.stderr  # loaded, not compiled


def test_writable_package_caches_beside_the_sources_per_digest():
    import saar_mj.compiled as c

    if not c._package_writable():
        pytest.skip("this install's package folder is read-only")
    code = "import os, saar_mj, numba; print(os.environ['NUMBA_CACHE_DIR'], numba.config.CACHE_DIR)"
    proc = _python(code, {"NUMBA_CACHE_DIR": ""})  # import saar_mj chooses
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(c.PACKAGE_DIR / "__pycache__" / f"numba-{c.kernel_digest()}")] * 2
    proc = _python(code, {"NUMBA_CACHE_DIR": "/somewhere/chosen"})
    assert proc.stdout.split() == ["/somewhere/chosen"] * 2  # the user's choice is left alone


def _package_copy(tmp_path) -> Path:
    import shutil

    import saar_mj.compiled as c

    pkg = tmp_path / "saar_mj"
    shutil.copytree(c.PACKAGE_DIR, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return pkg


def test_any_kernel_source_edit_moves_the_cache(tmp_path, monkeypatch):
    """numba checks a cached kernel against its own file only; the cache folder's digest covers
    every file with compiled code, so an edit of a callee's file (kernel_qp.py, inlined into
    kernel.py's entry points) starts a new folder, while an edit of plain Python does not."""
    import saar_mj.compiled as c

    pkg = _package_copy(tmp_path)
    monkeypatch.setattr(c, "PACKAGE_DIR", pkg)
    before = c.kernel_digest()
    assert before == c.kernel_digest()
    (pkg / "cli.py").write_text((pkg / "cli.py").read_text() + "\n# a comment\n")
    assert c.kernel_digest() == before
    (pkg / "saar" / "kernel_qp.py").write_text((pkg / "saar" / "kernel_qp.py").read_text().replace("    ", "    ", 1) + "\n")
    assert c.kernel_digest() != before


def test_only_code_that_compiles_makes_a_kernel_source(tmp_path):
    """A file is a kernel source when a line of its code compiles (a decorator naming njit, or an
    assignment of one); the word in a docstring or a comment does not count, so editing the
    documentation of compiled.py keeps the cache, while any edit of a file that compiles moves it."""
    import saar_mj.compiled as c

    names = {p.relative_to(c.PACKAGE_DIR).as_posix() for p in c.kernel_sources(c.PACKAGE_DIR)}
    assert {"saar/jit.py", "saar/linsolve.py", "saar/stepper.py", "sim/certificate.py", "metrics.py"} <= names
    assert "compiled.py" not in names and "bench.py" not in names
    root = tmp_path / "pkg"
    root.mkdir()
    kernels = {"a.py": "@njit\ndef f(x):\n    return x\n",
               "b.py": "    @numba.njit(cache=True)\n    def g(x):\n        return x\n",
               "c.py": "import numba\njit_fast = numba.njit(fastmath=True)\n",
               "d.py": "from .jit import njit_inline\n\n@njit_inline\ndef h(x):\n    return x\n"}
    prose = {"e.py": '"""Loads what ``njit(cache=True)`` cached."""\n# njit is numba\'s\nX = "njit"\n'}
    for name, text in {**kernels, **prose}.items():
        (root / name).write_text(text)
    assert [p.name for p in c.kernel_sources(root)] == sorted(kernels)
    before = c.kernel_digest(root)
    (root / "e.py").write_text(prose["e.py"] + '"""more about @njit kernels"""\n')
    assert c.kernel_digest(root) == before
    for name, text in kernels.items():
        (root / name).write_text(text + "# edited\n")
        assert c.kernel_digest(root) != before
        (root / name).write_text(text)
        assert c.kernel_digest(root) == before


def test_compile_prunes_the_caches_of_other_sources(tmp_path, monkeypatch):
    import saar_mj.compiled as c

    pkg = _package_copy(tmp_path)
    monkeypatch.setattr(c, "PACKAGE_DIR", pkg)
    monkeypatch.setattr(c, "_package_writable", lambda: True)
    monkeypatch.setattr(c, "_cache_parents", lambda: [pkg / "__pycache__"])
    current = pkg / "__pycache__" / f"numba-{c.kernel_digest()}"
    old = pkg / "__pycache__" / "numba-0123456789abcdef"
    legacy = pkg / "saar" / "__pycache__" / "kernel.closed_loop-670.py311.1.nbc"
    for folder in (current, old, legacy.parent):
        folder.mkdir(parents=True, exist_ok=True)
    (current / "keep.nbi").write_text("")
    (old / "stale.nbi").write_text("")
    legacy.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(current))
    removed = c.prune_stale()
    assert sorted(removed) == sorted([str(old), str(legacy)])
    assert (current / "keep.nbi").exists() and not old.exists() and not legacy.exists()


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes through permission bits")
def test_package_check_sees_a_read_only_folder(tmp_path, monkeypatch):
    import saar_mj.compiled as c

    pkg = tmp_path / "pkg"
    (pkg / "__pycache__").mkdir(parents=True)
    monkeypatch.setattr(c, "PACKAGE_DIR", pkg)
    assert c._package_writable()
    (pkg / "__pycache__").chmod(0o555)
    try:
        assert not c._package_writable()
    finally:
        (pkg / "__pycache__").chmod(0o755)


def test_trajectory_npz_uncompressed_by_default_and_compressed_on_request(tmp_path):
    from saar_mj.record.outputs import load_trajectory, write_outputs

    traj = {"t": np.arange(2000) * 1e-3, "x": np.random.default_rng(0).normal(size=(2000, 4, 3)), "d_s": 0.3}
    plain = write_outputs(tmp_path / "plain", {"status": "completed"}, traj)
    packed = write_outputs(tmp_path / "packed", {"status": "completed"}, traj, compress=True)
    import zipfile

    for folder, method in ((plain, zipfile.ZIP_STORED), (packed, zipfile.ZIP_DEFLATED)):
        with zipfile.ZipFile(folder / "trajectory.npz") as zf:
            assert {info.compress_type for info in zf.infolist()} == {method}
        back = load_trajectory(folder)
        np.testing.assert_array_equal(back["x"], traj["x"])
        assert float(back["d_s"]) == 0.3


def test_bench_times_whole_processes_and_sees_help_imports():
    from saar_mj.bench import help_modules, time_process

    times = time_process(("--help",), 2)
    assert len(times) == 2 and all(t > 0 for t in times)
    assert help_modules() == []
    with pytest.raises(RuntimeError, match="failed"):  # a failing command is reported, not timed
        time_process(("run", "no-such-scene.toml"), 1)


def test_bench_alternates_the_certificate_on_and_off_in_one_process():
    """The bench's in-process on / off figure: rounds of one run with the certificate and one without, in one
    case process; medians and each round's ratio, the cost per control step beside them."""
    from saar_mj.bench import _case_process

    r = _case_process(["--alternate", "2", "pointmass", "0.1"])
    assert isinstance(r, dict), r
    assert len(r["single"]) == 2 and all(x > 0 for x in r["single"])
    assert r["wall"] > 0 and r["off"] > 0 and r["cost"]["step"] > 0
    assert set(r["cost"]) == {"added", "step", "added_mean", "step_mean", "cpu"}
    assert "not a bench case" in _case_process(["--alternate", "2", "no-such-case"])  # said, not timed


def test_bench_prints_the_paper_scenes_on_off_ratios(capsys):
    """The bench's on / off lines for a body whose case and ``+off`` twin ran: in-process alternated, and whole
    processes alternated."""
    from saar_mj.bench import print_paper_on_off

    print_paper_on_off({"pointmass": {}, "pointmass+off": {}, "quadrotor": {}}, 0.1, repeats=1, processes=1)
    out = capsys.readouterr().out
    assert "paper scene, pointmass: run_scene wall with the body certificate / without = " in out
    assert "paper scene, pointmass: whole process `saar-mj run --body pointmass --body-filter on|off`" in out
    assert "quadrotor" not in out  # its +off twin did not run


def test_bench_floor_process_loads_the_run_kernels_only(monkeypatch):
    """The floor process imports numpy (MuJoCo with bodies) and the named kernels' code built ahead
    of time, nothing of the run; where that is not built it imports numba and loads them from its
    cache; it refuses kernels that are neither."""
    from saar_mj.bench import floor_time
    from saar_mj.bench_startup import floor

    assert floor_time("none", 1) > 0
    kernels = "['saar_mj.saar.kernel:closed_loop_batch', 'saar_mj.metrics:_min_distance2']"
    loaded = _loaded_after(f"from saar_mj.bench_startup import floor\nassert floor({kernels}, False) == 1")
    assert "saar_mj.saar.kernel" in loaded and f"saar_mj_aot_sequential_{c_digest()}" in loaded
    assert not {"numba", "mujoco", "scipy.linalg", "saar_mj.runner", "saar_mj.design"} & loaded
    loaded = _loaded_after(f"from saar_mj.bench_startup import floor\nfrom saar_mj import compiled\n"
                           f"compiled.ahead_of_time = lambda *a, **k: False\nassert floor({kernels}, False) >= 2")
    assert "numba" in loaded
    import saar_mj.compiled as c

    monkeypatch.setattr(c, "ahead_of_time", lambda *args, **kwargs: False)
    monkeypatch.setattr(c, "is_cached", lambda dispatcher: False)
    with pytest.raises(SystemExit, match="saar-mj compile"):
        floor(["saar_mj.saar.kernel:closed_loop_batch"], False)


def c_digest() -> str:
    from saar_mj import compiled

    return compiled.current_digest()


def test_compile_command_leaves_every_kernel_cached(capsys):
    """After `saar-mj compile` a fresh process finds in numba's cache every kernel that a run of
    each configuration it warms calls from Python (compiled.run_kernels), and every part of the
    code built ahead of time is there for these sources."""
    from saar_mj import aot, cli, compiled

    assert cli.main(["compile"]) == 0
    assert "kernels ready" in capsys.readouterr().out
    folder, digest = compiled.aot_place()
    assert all(aot.load(folder, part, digest) is not None for part in aot.PARTS)
    proc = _python("""
from saar_mj import compiled
from saar_mj.design import design
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions
fns = {}
from saar_mj.runner import compile_runs
for sc, body in compile_runs():
    system = build_reference(sc, design(sc), ControllerOptions())
    fns.update({f"{fn.__module__}.{fn.__name__}": fn for fn in compiled.run_kernels(system, sc, body)})
assert not any(fn.overloads for fn in fns.values())  # nothing compiled or loaded in this process yet
print(len(fns), sorted(name for name, fn in fns.items() if not compiled.is_cached(fn)))""")
    assert proc.returncode == 0, proc.stderr
    count, missing = proc.stdout.strip().splitlines()[-1].split(" ", 1)
    assert int(count) >= 8 and missing == "[]"


def test_a_run_loads_only_the_kernels_it_lists(tmp_path):
    """On numba's path, a reference-layer run loads one compiled library for its reference layer
    (closed_loop_batch, also its right-hand side), not closed_loop beside it, and the distance
    metric's; compiled.run_kernels names what it loads."""
    proc = _python(f"""
from saar_mj.saar import jit
jit.load()  # numba's dispatchers, not the code built ahead of time
from saar_mj import compiled
from saar_mj.runner import run_scene, resolve_scene
from saar_mj.saar import kernel
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.design import design
from saar_mj.saar.reference import ControllerOptions
run_scene(None, body="none", duration=0.05, progress=False, out_dir={str(tmp_path / "run")!r})
sc = resolve_scene(None)
listed = compiled.run_kernels(build_reference(sc, design(sc), ControllerOptions()), sc, "none")
print([fn.__name__ for fn in listed], bool(kernel.closed_loop.overloads), bool(kernel.closed_loop_batch.overloads))""")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "['_min_distance2', 'closed_loop_batch'] False True"


def test_cli_freezes_the_collector_before_exit():
    """main() leaves its objects to the interpreter's exit without cycle collections over them
    (gc.freeze), on errors too."""
    import gc

    from saar_mj import cli

    gc.unfreeze()
    try:
        assert cli.main(["run", "no-such-scene.toml", "--quiet"]) == 2
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_a_run_imports_its_modules_without_collections(tmp_path):
    """`saar-mj run` imports numba, MuJoCo and the kernel modules with the cycle collector paused:
    no collection runs between numba's import and the bodies' modules' (there were over a hundred),
    and the collector runs again during the run."""
    proc = _python(f"""
import gc, sys
from saar_mj import cli
seen = []
gc.callbacks.append(lambda phase, info: phase == "start" and seen.append(
    ("numba" in sys.modules, "saar_mj.sim.physics" in sys.modules)))
assert cli.main(["run", "--body", "pointmass", "--duration", "0.2", "--quiet", "--out", {str(tmp_path / "run")!r}]) == 0
print(sum(numba and not physics for numba, physics in seen), sum(physics for _, physics in seen))""")
    assert proc.returncode == 0, proc.stderr
    during_imports, after = map(int, proc.stdout.split())
    assert during_imports == 0 and after > 0


def test_bench_startup_phases_add_up():
    """The bench's start-up table: every phase of a fresh run process is timed, the run's code
    built ahead of time is imported (numba is not), and what is left (interpreter start, exit) is
    small and positive."""
    from saar_mj.bench import startup_table

    phases, outside = startup_table("none", runs=1)
    assert {"import numpy", "import the run's code built ahead of time",
            "import the Radau solver (saar_mj.saar.radau)"} <= set(phases)
    assert all(v > 0 for v in phases.values())
    assert "import numba" not in phases and not any(name.startswith("index checks") for name in phases)
    assert 0 < outside < sum(phases.values())


def test_cached_kernels_load_without_the_compiler_setup(tmp_path):
    """With every kernel of a run cached, a fresh process loads them with numba's compiler
    registries left alone (no refresh), gets the outputs of this process's run, and can still
    compile a new function afterwards."""
    from saar_mj.runner import run_scene

    here = run_scene(None, body="none", duration=0.3, progress=False)  # also caches the run's kernels
    out = tmp_path / "x.npy"
    proc = _python(f"""
import numpy as np
from numba.core import base
from saar_mj.saar import jit
jit.load()  # numba's dispatchers, not the code built ahead of time
calls = []
refresh = base.BaseContext.refresh
base.BaseContext.refresh = lambda self: (calls.append(1), refresh(self))[1]
from saar_mj.runner import run_scene
r = run_scene(None, body="none", duration=0.3, progress=False)
loaded_without = len(calls)
np.save({str(out)!r}, r.trajectory["x"])
import sys
import numba
@numba.njit
def twice(v):
    return 2.0 * v
value = twice(1.5)
blas_before = "scipy.linalg" in sys.modules
@numba.njit
def dot(a, b):
    return np.dot(a, b)  # BLAS: its bindings are imported for this compile
value += dot(np.ones(3), np.ones(3))
print(loaded_without, len(calls) > 0, value, blas_before, "scipy.linalg" in sys.modules)""")
    assert proc.returncode == 0, proc.stderr
    loaded_without, compiled_after, value, blas_before, blas_after = proc.stdout.strip().splitlines()[-1].split()
    assert loaded_without == "0" and compiled_after == "True" and float(value) == 6.0
    assert (blas_before, blas_after) == ("False", "True")
    np.testing.assert_array_equal(np.load(out), here.trajectory["x"])
